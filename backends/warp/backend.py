"""The warp backend: the MuJoCo backend's compiled models, stepped by MuJoCo Warp (``mujoco_warp``).

Everything but the stepping is the MuJoCo backend's: the same compiled MJCF and solver settings, the same
spawns, pushes and readout of ``qpos``/``qvel``/``sensordata`` into the named state, for the legged family
(``WarpBackend``) and the fixed-base articulated one (``WarpArticulatedBackend``, ``WarpPartsBackend``: the
Shadow Hands, whose readout adds ``site_xpos``, ``xpos`` and ``mocap_pos``).  Here those arrays are
torch views of the warp arrays on the warp device (``wp.to_torch``, no copies), and the named state is
filled on that device (``fills_on_device``): on a GPU a policy step touches the host only for resets, pushes
and per-env model randomisation, which are drawn there and written into the device arrays.

Per policy step: the PD targets into ``ctrl``, ``decimation`` calls of ``mjw.step``, then the position and
velocity stages and their sensors at the new state (as the MuJoCo backend's persistent batch does), so
positions, velocities and contact detection are current; contact forces and ``torques`` are those of the last
physics substep.  On CUDA, warp runs on torch's current stream, so the two never race over the arrays.
"""

from __future__ import annotations

import contextlib
import io
import os
from collections.abc import Collection
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np
import torch
from lapp_backends import refuse
from lapp_backends.mujoco.articulated import ArticulatedBackend
from lapp_backends.mujoco.backend import MujocoBackend
from lapp_backends.mujoco.parts import PartsBackend
from lapp_backends.robots import resolve_robot
from lapp_backends.warp.support import check_supported

if TYPE_CHECKING:
    from lapp_cli.spec.errors import SpecProblem
    from lapp_cli.spec.models import SimSpec

# what set_const derives from masses and inertias (its FIXED and INERT0 groups)
MASS_DERIVED = ("body_subtreemass", "body_invweight0", "dof_invweight0", "tendon_invweight0", "actuator_acc0")


def same_device(a: str | torch.device, b: str | torch.device) -> bool:
    """``cuda`` and ``cuda:0`` are one device (torch.device compares them unequal)."""
    a, b = torch.device(a), torch.device(b)
    return a.type == b.type and (a.index or 0) == (b.index or 0)


def warp_device(wanted: str) -> str:
    """The warp device name for ``sim.warp_device`` ("auto": the first CUDA device warp sees, else cpu)."""
    import warp as wp

    if wanted == "auto":
        return "cuda:0" if wp.get_cuda_device_count() > 0 else "cpu"
    return "cuda:0" if wanted == "cuda" else wanted


class WarpBackend(MujocoBackend):
    """The legged family on MuJoCo Warp (``sim.backend = "warp"``); its named state lives on the warp device."""

    def __new__(cls, sim: SimSpec, device: str | None = None, reads: Collection[str] | None = None) -> WarpBackend:
        robot = resolve_robot(sim.robot) if cls is WarpBackend else None
        if robot is not None and robot.parts:
            return object.__new__(WarpPartsBackend)
        if robot is not None and robot.mjcf is not None:
            return object.__new__(WarpArticulatedBackend)
        return object.__new__(cls)

    label = "warp"
    fills_on_device = True
    # per world: room for every foot and body contact of a tumbling Go2, and the constraint rows they make
    contacts_per_world = 64
    constraints_per_world = 256

    @classmethod
    def check_supported(cls, sim: SimSpec) -> list[SpecProblem]:
        """What of ``sim`` warp cannot run (``support.check_supported``)."""
        return check_supported(sim)

    def __init__(self, sim: SimSpec, device: str | None = None, reads: Collection[str] | None = None) -> None:
        refuse(check_supported(sim))
        os.environ.setdefault("WARP_CACHE_PATH", os.path.expanduser("~/.cache/warp"))  # kernels compile once
        import warp as wp

        self.wp_device = warp_device(sim.warp_device)
        self.device = wp.device_to_torch(self.wp_device)
        super().__init__(sim, device, reads)  # type: ignore[arg-type]

    def _require_cpu(self, device: str | None, label: str) -> None:  # type: ignore[override]
        """The state is where warp steps (``sim.warp_device``); a caller asking for another device is told so."""
        if device is not None and not same_device(device, self.device):
            raise ValueError(f"the {label} backend keeps its named state on its warp device ({self.device}); "
                             f"set sim.warp_device, or move tensors to {device} above it")

    def _load(self) -> None:
        import mujoco_warp as mjw
        import warp as wp

        wp.config.quiet = True
        self.nthread = 1
        self._wp, n = wp, self.num_envs
        self._mjw = mjw
        # a fresh MjData, not forwarded: at qpos0 the robot may stand inside a terrain (a one-tile stairs
        # pyramid), and put_data would size the contact buffer to those contacts; every env is reset first
        host = mujoco.MjData(self.model)
        with wp.ScopedDevice(self.wp_device):
            self.wmodel = mjw.put_model(self.model)
            if hasattr(self.wmodel.opt, "warn_overflow"):  # solver-limit notices, one line per world and step
                self.wmodel.opt.warn_overflow = False
            self.wdata = mjw.put_data(self.model, host, nworld=n, nconmax=self.contacts_per_world,
                                      njmax=self.constraints_per_world)
        self._on_host = self.wp_device == "cpu"
        self._bind_state_arrays()
        self._reset_mask = wp.zeros(n, dtype=bool, device=self.wp_device)
        self._per_env_host: dict[str, np.ndarray] = {}
        self._graph: Any = None  # the recorded policy-step physics (sim.warp_graph)
        self._torch_stream: Any = None
        self._warp_stream: Any = None
        self._capture_stream: Any = None
        wp.synchronize_device(self.wp_device)  # the uploads above, before torch's stream reads them

    def _array(self, name: str) -> torch.Tensor:
        """A torch view (no copy) of the warp data's per-world array ``name``."""
        return self._wp.to_torch(getattr(self.wdata, name))

    def _setup_constants(self) -> None:
        """The MuJoCo backend's index arrays into the simulator's arrays, as tensors on the device."""
        super()._setup_constants()
        for name in self.index_arrays:
            host = np.asarray(getattr(self, name))
            setattr(self, name, torch.as_tensor(host.astype(np.int64) if host.dtype.kind in "iu" else host,
                                                device=self.device))

    def _stream(self) -> Any:
        """On CUDA, warp's launches and copies on torch's current stream: ordered with the torch reads and
        writes of the same arrays, with no synchronisation (the warp stream is made once per torch stream)."""
        if self._on_host:
            return contextlib.nullcontext()
        wp, current = self._wp, torch.cuda.current_stream(self.device)
        if self._torch_stream != current.cuda_stream:  # a new wrapper object per call: compare the handles
            self._torch_stream, self._warp_stream = current.cuda_stream, wp.stream_from_torch(current)
        return wp.ScopedStream(self._warp_stream, sync_enter=False)

    def _record(self) -> Any:
        """The policy step's physics recorded as a graph (not run).  On CUDA on a stream of its own: CUDA
        records nothing on torch's default (legacy) stream; the graph is then replayed on torch's stream."""
        wp = self._wp
        if self._on_host:
            own_stream: Any = contextlib.nullcontext()
        else:  # the launches go to the device's current stream: make it the capture's
            if self._capture_stream is None:
                self._capture_stream = wp.Stream(self.wp_device)
            own_stream = wp.ScopedStream(self._capture_stream, sync_enter=False)
        with own_stream, wp.ScopedCapture(device=self.wp_device) as capture:
            self._physics()
        return capture.graph

    def _host_copy(self, array: Any) -> np.ndarray:
        """A warp array's values on the host: warp copies on CUDA's legacy stream, so torch's stream (which
        wrote them) is waited for first."""
        if not self._on_host:
            torch.cuda.current_stream(self.device).synchronize()
        return array.numpy()

    def reset(self, ids: Any = None) -> None:
        with self._stream():
            super().reset(ids)

    def step(self, actions: torch.Tensor) -> Any:
        with self._stream():
            return super().step(actions)

    def _quietly(self, fn: Any, *args: Any) -> None:
        """Warp prints solver-limit notices from its kernels on older versions; keep them off the terminal."""
        with contextlib.redirect_stdout(io.StringIO()):
            fn(*args)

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
        self._quietly(self._mjw.reset_data, self.wmodel, self.wdata, self._reset_mask)

    def _settle(self, rows: np.ndarray) -> None:
        self._quietly(self._mjw.forward, self.wmodel, self.wdata)

    def _physics(self) -> None:
        for _ in range(self.decimation):
            self._quietly(self._mjw.step, self.wmodel, self.wdata)
        self._current_stages()

    def _advance(self) -> torch.Tensor:
        """``decimation`` warp steps from the written state; warp flags no envs (NaNs: ``_exploded``).
        With ``sim.warp_graph`` the first step runs the kernels (compiling them) and then records them as a
        graph without running them again; every later step replays that graph."""
        if not self.sim.warp_graph:
            self._physics()
        elif self._graph is None:
            self._physics()  # runs (and compiles) every kernel the graph will hold
            self._graph = self._record()
        else:
            self._wp.capture_launch(self._graph)
        return torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)

    def close(self) -> None:
        self.wdata = self.wmodel = self._graph = None  # type: ignore[assignment]

    # ------------------------------------------------------------------ per-env model fields
    def _per_env(self, field: str) -> np.ndarray:
        """Host rows (n, ...) of a model field made per-world on the device: warp indexes a model field by
        ``world % rows``, so a field of n rows gives each world its own value (one row is shared by all)."""
        if field not in self._per_env_host:
            shared = getattr(self.wmodel, field)
            first = self._host_copy(shared)[:1]  # one device read
            rows = np.broadcast_to(first, (self.num_envs, *first.shape[1:])).copy()
            per_world = self._wp.array(rows, dtype=shared.dtype, device=self.wp_device)
            setattr(self.wmodel, field, per_world)
            self._graph = None  # it holds the shared row's address: record it again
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
                        self._per_env_host[field][:] = self._host_copy(getattr(self.wmodel, field))

    def render(self, renderer: Any, env: int = 0, camera: Any = -1, decorate: Any = None) -> np.ndarray:
        """RGB frame of simulation ``env`` through a caller-owned ``mujoco.Renderer`` (from the host arrays)."""
        if getattr(self, "_render_data", None) is None:
            self._render_data = mujoco.MjData(self.model)
        data = self._render_data
        data.qpos[:], data.qvel[:] = self._qpos[env].cpu().numpy(), self._qvel[env].cpu().numpy()
        if self.model.nmocap:  # the goal markers
            data.mocap_pos[:] = self._host_copy(self.wdata.mocap_pos)[env]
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


class WarpArticulatedBackend(WarpBackend, ArticulatedBackend):
    """A fixed-base robot of its own MJCF on MuJoCo Warp: the articulated family's model and readout."""

    # fingers on objects: the hands' densest scene (kettle, random actions) reached 18 contacts, 153 rows
    constraints_per_world = 512


class WarpPartsBackend(WarpArticulatedBackend, PartsBackend):
    """The packaged-parts robots (the Shadow Hands) on MuJoCo Warp."""
