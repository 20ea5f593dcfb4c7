"""The warp backend: the MuJoCo backend's compiled Go2 model, stepped by MuJoCo Warp (``mujoco_warp``).

Everything but the stepping is the MuJoCo backend's: the same compiled MJCF and solver settings, the same
spawns, pushes and readout of ``qpos``/``qvel``/``sensordata`` into the named state.  Those arrays are
host numpy arrays: on warp's CPU device they are the warp arrays themselves (no copies); on a GPU they are
mirrors, pulled once per policy step and pushed back after a host write (a reset or a push).  The named
state therefore lives on the host for now; a fill on the device is the next step towards GPU speed.

Per policy step: the PD targets into ``ctrl``, ``decimation`` calls of ``mjw.step``, then the position and
velocity stages and their sensors at the new state (as the MuJoCo backend's persistent batch does), so
positions, velocities and contact detection are current; contact forces and ``torques`` are those of the last
physics substep.
"""

from __future__ import annotations

import contextlib
import io
import os
from collections.abc import Collection
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np
from lapp_backends.mujoco.backend import MujocoBackend
from lapp_backends.warp.support import check_supported

if TYPE_CHECKING:
    from lapp_cli.spec.models import SimSpec

# per world: room for every foot and body contact of a tumbling Go2, and the constraint rows they make
CONTACTS_PER_WORLD = 64
CONSTRAINTS_PER_WORLD = 256
MIRRORED = ("qpos", "qvel", "ctrl", "sensordata", "actuator_force")
# what set_const derives from masses and inertias (its FIXED and INERT0 groups)
MASS_DERIVED = ("body_subtreemass", "body_invweight0", "dof_invweight0", "tendon_invweight0", "actuator_acc0")


def warp_device(wanted: str) -> str:
    """The warp device name for ``sim.warp_device`` ("auto": the first CUDA device warp sees, else cpu)."""
    import warp as wp

    if wanted == "auto":
        return "cuda:0" if wp.get_cuda_device_count() > 0 else "cpu"
    return "cuda:0" if wanted == "cuda" else wanted


class WarpBackend(MujocoBackend):
    """The legged family on MuJoCo Warp (``sim.backend = "warp"``)."""

    def __new__(cls, sim: SimSpec, device: str = "cpu", reads: Collection[str] | None = None) -> WarpBackend:
        return object.__new__(cls)

    label = "warp"  # its named state is on the host too (see the module docstring)

    def __init__(self, sim: SimSpec, device: str = "cpu", reads: Collection[str] | None = None) -> None:
        check_supported(sim)
        os.environ.setdefault("WARP_CACHE_PATH", os.path.expanduser("~/.cache/warp"))  # kernels compile once
        super().__init__(sim, device, reads)

    def _load(self) -> None:
        import mujoco_warp as mjw
        import warp as wp

        wp.config.quiet = True
        self.nthread = 1
        self.wp_device = warp_device(self.sim.warp_device)
        self._wp, n = wp, self.num_envs
        self._mjw = mjw
        # a fresh MjData, not forwarded: at qpos0 the robot may stand inside a terrain (a one-tile stairs
        # pyramid), and put_data would size the contact buffer to those contacts; every env is reset first
        host = mujoco.MjData(self.model)
        with wp.ScopedDevice(self.wp_device):
            self.wmodel = mjw.put_model(self.model)
            if hasattr(self.wmodel.opt, "warn_overflow"):  # solver-limit notices, one line per world and step
                self.wmodel.opt.warn_overflow = False
            self.wdata = mjw.put_data(self.model, host, nworld=n, nconmax=CONTACTS_PER_WORLD,
                                      njmax=CONSTRAINTS_PER_WORLD)
        self._on_host = self.wp_device == "cpu"
        arrays = {name: getattr(self.wdata, name) for name in MIRRORED}
        # on the CPU device the host arrays are the warp arrays; on a GPU, copies kept in step
        self._host = {name: a.numpy() if self._on_host else np.array(a.numpy()) for name, a in arrays.items()}
        self._qpos, self._qvel, self._ctrl = self._host["qpos"], self._host["qvel"], self._host["ctrl"]
        self._sensordata, self._actuator_force = self._host["sensordata"], self._host["actuator_force"]
        self._reset_mask = wp.zeros(n, dtype=bool, device=self.wp_device)
        self._per_env_host: dict[str, np.ndarray] = {}

    # ------------------------------------------------------------------ host <-> device
    def _push_to_device(self, names: tuple[str, ...] = ("qpos", "qvel", "ctrl")) -> None:
        if not self._on_host:
            for name in names:
                getattr(self.wdata, name).assign(self._host[name])

    def _pull_from_device(self) -> None:
        if not self._on_host:
            for name in MIRRORED:
                self._host[name][:] = getattr(self.wdata, name).numpy()

    def _quietly(self, fn: Any, *args: Any) -> None:
        """Warp prints solver-limit notices from its kernels on older versions; keep them off the terminal."""
        with contextlib.redirect_stdout(io.StringIO()):
            fn(*args)
        if self.wp_device != "cpu":
            self._wp.synchronize_device(self.wp_device)

    def _current_stages(self) -> None:
        """Positions, velocities and their sensors at the state just reached (contact forces stay the last
        substep's), as the MuJoCo backend's persistent batch leaves them."""
        m, d, mjw = self.wmodel, self.wdata, self._mjw
        for stage in (mjw.fwd_position, mjw.sensor_pos, mjw.fwd_velocity, mjw.sensor_vel):
            self._quietly(stage, m, d)

    # ------------------------------------------------------------------ protocol
    def _clear(self, rows: np.ndarray) -> None:
        mask = np.zeros(self.num_envs, dtype=bool)
        mask[rows] = True
        self._reset_mask.assign(mask)
        self._pull_from_device()
        self._quietly(self._mjw.reset_data, self.wmodel, self.wdata, self._reset_mask)
        self._pull_from_device()

    def _settle(self, rows: np.ndarray) -> None:
        self._push_to_device()
        self._quietly(self._mjw.forward, self.wmodel, self.wdata)
        self._pull_from_device()

    def _advance(self) -> np.ndarray:
        """``decimation`` warp steps from the written host state; warp flags no envs (NaNs: ``_exploded``)."""
        self._push_to_device()
        for _ in range(self.decimation):
            self._quietly(self._mjw.step, self.wmodel, self.wdata)
        self._current_stages()
        self._pull_from_device()
        return np.zeros(self.num_envs, dtype=bool)

    def close(self) -> None:
        self.wdata = self.wmodel = None  # type: ignore[assignment]

    # ------------------------------------------------------------------ per-env model fields
    def _per_env(self, field: str) -> np.ndarray:
        """Host rows (n, ...) of a model field made per-world on the device: warp indexes a model field by
        ``world % rows``, so a field of n rows gives each world its own value (one row is shared by all)."""
        if field not in self._per_env_host:
            shared = getattr(self.wmodel, field)
            first = shared.numpy()[:1]  # one device read
            rows = np.broadcast_to(first, (self.num_envs, *first.shape[1:])).copy()
            per_world = self._wp.array(rows, dtype=shared.dtype, device=self.wp_device)
            setattr(self.wmodel, field, per_world)
            self._per_env_host[field] = per_world.numpy() if self._on_host else rows
        return self._per_env_host[field]

    def _model_changed(self, rows: np.ndarray, masses: bool) -> None:
        """Push the written per-env fields; after a mass change, ``set_const`` recomputes what masses derive
        in every world, into per-world rows of those fields (shared rows would be written by all worlds)."""
        if masses:
            for field in MASS_DERIVED:
                if getattr(self.wmodel, field).size:
                    self._per_env(field)
        if not self._on_host:
            for field, host in self._per_env_host.items():
                getattr(self.wmodel, field).assign(host)
        if masses:
            groups = self._mjw.SetConstGroup.FIXED | self._mjw.SetConstGroup.INERT0
            self._quietly(self._mjw.set_const, self.wmodel, self.wdata, groups)
            if not self._on_host:
                for field in MASS_DERIVED:
                    if field in self._per_env_host:
                        self._per_env_host[field][:] = getattr(self.wmodel, field).numpy()

    def render(self, renderer: Any, env: int = 0, camera: Any = -1, decorate: Any = None) -> np.ndarray:
        """RGB frame of simulation ``env`` through a caller-owned ``mujoco.Renderer`` (from the host arrays)."""
        if getattr(self, "_render_data", None) is None:
            self._render_data = mujoco.MjData(self.model)
        data = self._render_data
        data.qpos[:], data.qvel[:] = self._qpos[env], self._qvel[env]
        mujoco.mj_forward(self.model, data)
        renderer.update_scene(data, camera)
        if decorate is not None:
            decorate(renderer.scene, data)
        return renderer.render()

    def info(self) -> dict[str, Any]:
        return {**super().info(), "backend": "warp", "device": self.wp_device, "nthread": None}

    def __repr__(self) -> str:
        return (f"WarpBackend(robot={self.robot.name!r}, terrain={self.terrain.kind!r}, "
                f"num_envs={self.num_envs}, device={self.wp_device!r})")
