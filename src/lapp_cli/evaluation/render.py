"""Offscreen rendering for ``lapp play``: a tracking camera on one env, frames to mp4, GIF or PNG files.

MuJoCo picks its OpenGL platform when it is first imported, so ``select_gl`` must run before that:
``$MUJOCO_GL`` if set, else EGL (Mesa's llvmpipe renders on the CPU without a display), else OSMesa.
System packages (Debian/Ubuntu): EGL needs ``libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0``;
OSMesa needs ``libosmesa6``.
"""

from __future__ import annotations

import ctypes.util
import math
import os
import sys
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from lapp_cli.spec.errors import SpecError

EGL_PACKAGES = "libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0"
OSMESA_PACKAGES = "libosmesa6"
GROUND_RGBA = (0.80, 0.82, 0.84, 1.0)
ROBOT_RGBA = (0.22, 0.24, 0.28, 1.0)
GRID_RGBA = (0.20, 0.24, 0.30, 1.0)
FOOT_DOWN_RGBA = (0.95, 0.45, 0.10, 1.0)  # a foot in contact is orange: the gait is visible in the video


class RenderError(RuntimeError):
    """Rendering is not possible here; the message says which packages or setting would fix it."""


def select_gl() -> str:
    """Choose MuJoCo's headless OpenGL platform (before ``import mujoco``); returns its name."""
    chosen = os.environ.get("MUJOCO_GL", "").strip().lower()
    if chosen:
        return chosen
    if "mujoco" in sys.modules:  # too late to choose; whatever it picked has to do
        return "default"
    if ctypes.util.find_library("EGL"):
        chosen = "egl"
    elif ctypes.util.find_library("OSMesa"):
        chosen = "osmesa"
    else:
        raise RenderError(f"no headless OpenGL found: install EGL ({EGL_PACKAGES}) or OSMesa "
                          f"({OSMESA_PACKAGES}), e.g. apt-get install {EGL_PACKAGES}")
    os.environ["MUJOCO_GL"] = chosen
    return chosen


class TrackingRenderer:
    """Draws one env of a MuJoCo backend from a camera that follows the robot's base.  Close it (or use
    ``with``): the OpenGL context and the ``mujoco.Renderer`` are freed explicitly."""

    def __init__(self, backend: Any, width: int = 640, height: int = 480, distance: float = 2.0,
                 azimuth: float = 120.0, elevation: float = -18.0) -> None:
        import mujoco

        if not hasattr(backend, "render"):
            raise SpecError(None, "sim.backend", f"backend {type(backend).__name__} cannot render frames "
                            "(it has no render method)")
        self.backend = backend
        model = _display_model(backend, width, height)
        try:
            self.renderer = mujoco.Renderer(model, height=height, width=width)
        except Exception as exc:  # the GL platform is fixed at import: say how to pick another
            raise RenderError(f"cannot open an offscreen OpenGL context (MUJOCO_GL="
                              f"{os.environ.get('MUJOCO_GL', 'unset')}): {exc}. Install EGL ({EGL_PACKAGES}) "
                              f"and set MUJOCO_GL=egl, or OSMesa ({OSMESA_PACKAGES}) and MUJOCO_GL=osmesa") from exc
        self.camera = mujoco.MjvCamera()
        self.camera.distance, self.camera.azimuth, self.camera.elevation = distance, azimuth, elevation
        self._legged = bool(backend.robot.feet)
        if self._legged:
            self.camera.type = mujoco.mjtCamera.mjCAMERA_TRACKING
            self.camera.trackbodyid = model.body(backend.robot.base).id
        else:  # a fixed scene (the hands and their objects): a still camera on the middle of its bodies
            data = mujoco.MjData(model)
            mujoco.mj_forward(model, data)
            self.camera.type = mujoco.mjtCamera.mjCAMERA_FREE
            self.camera.lookat[:] = data.xpos[1:].mean(axis=0)
            self.camera.distance, self.camera.elevation = 1.2, -25.0
        self._feet = {model.geom(f).id: i for i, f in enumerate(backend.robot.feet)}
        self._model = model
        self._env = 0

    def frame(self, env: int = 0) -> np.ndarray:
        """RGB (H, W, 3) uint8 of ``env`` now."""
        self._env = env
        return self.backend.render(self.renderer, env, self.camera, self._decorate).copy()

    def _decorate(self, scene: Any, data: Any) -> None:
        import mujoco

        if not self._legged:  # the scene keeps its own colours and floor
            return
        contacts = np.asarray(self.backend.state["feet_contacts"][self._env]) > 0.5
        for i in range(scene.ngeom):
            g = scene.geoms[i]
            if g.objtype == int(mujoco.mjtObj.mjOBJ_GEOM) and g.objid in self._feet:
                g.rgba[:] = FOOT_DOWN_RGBA if contacts[self._feet[g.objid]] else ROBOT_RGBA
        base = data.xpos[self.camera.trackbodyid]
        _draw_grid(scene, float(base[0]), float(base[1]), self.backend.ground_height)

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None

    def __enter__(self) -> TrackingRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _display_model(backend: Any, width: int, height: int) -> Any:
    """A copy of the backend's model with a framebuffer of this size and colours that read on video."""
    import copy

    model = copy.deepcopy(backend.model)
    model.vis.global_.offwidth = max(width, model.vis.global_.offwidth)
    model.vis.global_.offheight = max(height, model.vis.global_.offheight)
    model.vis.headlight.ambient[:] = 0.45
    model.vis.headlight.diffuse[:] = 0.55
    if backend.robot.feet:  # a legged robot on terrain: one colour for the ground, one for the robot
        ground = model.geom_bodyid == 0
        model.geom_rgba[ground] = GROUND_RGBA
        model.geom_rgba[~ground] = ROBOT_RGBA
    return model


def _draw_grid(scene: Any, cx: float, cy: float, ground_height: Any, half: float = 5.0, spacing: float = 1.0,
               piece: float = 0.5) -> None:
    """Lines every ``spacing`` m around (cx, cy), laid on the terrain in pieces: motion reads against them."""
    import mujoco
    import torch

    ticks = np.arange(math.floor((cx - half) / spacing), math.ceil((cx + half) / spacing) + 1) * spacing
    yticks = np.arange(math.floor((cy - half) / spacing), math.ceil((cy + half) / spacing) + 1) * spacing
    along = np.arange(-half, half + 1e-9, piece)
    starts, ends = [], []
    for x in ticks:  # lines along y
        ys = cy + along
        starts += [(x, a) for a in ys[:-1]]
        ends += [(x, b) for b in ys[1:]]
    for y in yticks:  # lines along x
        xs = cx + along
        starts += [(a, y) for a in xs[:-1]]
        ends += [(b, y) for b in xs[1:]]
    p0, p1 = np.array(starts), np.array(ends)
    both = np.concatenate([p0, p1])
    z = ground_height(torch.from_numpy(both[:, 0]), torch.from_numpy(both[:, 1])).numpy().astype(np.float64)
    z0, z1 = z[:len(p0)] + 0.004, z[len(p0):] + 0.004
    rgba = np.array(GRID_RGBA, dtype=np.float32)
    for k in range(len(p0)):
        if scene.ngeom >= scene.maxgeom:
            return
        g = scene.geoms[scene.ngeom]
        mujoco.mjv_initGeom(g, mujoco.mjtGeom.mjGEOM_LINE, np.zeros(3), np.zeros(3), np.eye(3).ravel(), rgba)
        mujoco.mjv_connector(g, mujoco.mjtGeom.mjGEOM_LINE, 3.0, np.array([*p0[k], z0[k]]),
                             np.array([*p1[k], z1[k]]))
        scene.ngeom += 1


# --- where frames go ------------------------------------------------------------------------------


class FrameSink(Protocol):
    path: Path

    def add(self, frame: np.ndarray) -> None: ...

    def close(self) -> None: ...


def ffmpeg_available() -> bool:
    try:
        import imageio_ffmpeg

        imageio_ffmpeg.get_ffmpeg_exe()
    except (ImportError, RuntimeError):
        return False
    return True


class Mp4Sink:
    def __init__(self, path: Path, fps: float) -> None:
        import imageio.v2 as imageio

        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        self._writer = imageio.get_writer(str(path), fps=fps, codec="libx264", quality=7,
                                          pixelformat="yuv420p", macro_block_size=16)
        self.count = 0

    def add(self, frame: np.ndarray) -> None:
        self._writer.append_data(frame)
        self.count += 1

    def close(self) -> None:
        self._writer.close()


class GifSink:
    """Frames kept as palette images (a GIF is written in one go), at most 480 px wide."""

    def __init__(self, path: Path, fps: float) -> None:
        self.path, self.fps = path, fps
        self._frames: list[Any] = []
        self.count = 0

    def add(self, frame: np.ndarray) -> None:
        from PIL import Image

        img = Image.fromarray(frame)
        if img.width > 480:
            img = img.resize((480, round(img.height * 480 / img.width)))
        self._frames.append(img.quantize(colors=128))
        self.count += 1

    def close(self) -> None:
        if not self._frames:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        first, *rest = self._frames
        first.save(self.path, save_all=True, append_images=rest, duration=round(1000 / self.fps), loop=0)


class PngSink:
    def __init__(self, folder: Path) -> None:
        self.path = folder
        folder.mkdir(parents=True, exist_ok=True)
        self.count = 0

    def add(self, frame: np.ndarray) -> None:
        from PIL import Image

        Image.fromarray(frame).save(self.path / f"frame_{self.count:05d}.png")
        self.count += 1

    def close(self) -> None:
        pass


def open_sink(video: Path | None, frames: Path | None, fps: float) -> tuple[Mp4Sink | GifSink | PngSink, str]:
    """Where the frames go, and a note when the wish could not be met as asked (no mp4 encoder)."""
    if frames is not None:
        return PngSink(frames), ""
    assert video is not None
    if video.suffix.lower() == ".gif":
        return GifSink(video, fps), ""
    if ffmpeg_available():
        return Mp4Sink(video, fps), ""
    gif = video.with_suffix(".gif")
    return GifSink(gif, fps), f"no mp4 encoder (imageio-ffmpeg is not installed): writing {gif} instead"
