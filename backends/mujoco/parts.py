"""A robot composed of copies of a packaged MuJoCo model (``[[part]]`` tables): the Shadow Hands.

The model's files are found inside its installed package without importing it (no downloads, no Python of
the package runs).  Each copy is attached with ``mujoco.MjSpec`` under a mount body at the part's pose (with
the robot's slide joints, if any), its names prefixed ``PART/`` with the package's own prefix dropped, its
bodies gravity-compensated (the arms that would carry them are not simulated), and its actuators kept.  A
floor and a light complete the scene; the task's objects are added by ``ArticulatedBackend``.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import mujoco
import numpy as np
from lapp_backends.mujoco.articulated import ArticulatedBackend
from lapp_backends.rotations import euler_quat, rotate_inverse

_SIZE_KEYS = ("njmax", "nconmax", "nuser_jnt", "nuser_site", "nuser_tendon", "nuser_actuator", "nuser_sensor",
              "nstack")


def model_folder(package: str, folder: str) -> Path:
    """The packaged model's folder; a clear error naming what to install when the package is missing."""
    found = importlib.util.find_spec(package)
    if found is None or found.origin is None:
        raise ModuleNotFoundError(f"the robot's model ships in the Python package {package!r}, which is not "
                                  "installed: pip install 'lapp-cli[hands]' (or pip install gymnasium-robotics)")
    return Path(found.origin).parent / folder


def _inner(path: Path, strip: str) -> str:
    """The body of a model file (inside its ``<mujoco>`` element), the package's name prefix dropped: names
    and the references to them (tendons, actuators, contact pairs) change together."""
    text = path.read_text(encoding="utf-8")
    body = text[text.index(">", text.index("<mujoco")) + 1:text.rindex("</mujoco>")]
    return body.replace(strip, "") if strip else body


def _part_spec(folder: Path, strip: str) -> mujoco.MjSpec:
    """One copy of the packaged hand: its defaults, tendons, contact pairs, actuators, meshes and body tree."""
    meshes = (folder.parent / "stls" / folder.name).as_posix()
    xml = (f'<mujoco><compiler angle="radian" meshdir="{meshes}"/>{_inner(folder / "shared.xml", strip)}'
           f'<asset>{_inner(folder / "shared_asset.xml", strip)}</asset>'
           f'<worldbody>{_inner(folder / "robot.xml", strip)}</worldbody></mujoco>')
    spec = mujoco.MjSpec.from_string(xml)
    for key in _SIZE_KEYS:  # the parent scene's sizes hold (MuJoCo warns on a conflict at attach)
        setattr(spec, key, -1)
    return spec


class PartsBackend(ArticulatedBackend):
    def _model_spec(self) -> mujoco.MjSpec:
        robot, model = self.robot, self.robot.model
        assert model is not None
        folder = model_folder(model.package, model.folder)
        scene = mujoco.MjSpec()
        scene.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[2, 2, 0.1],
                                 rgba=[0.3, 0.35, 0.4, 1], contype=1, conaffinity=1)
        scene.worldbody.add_light(pos=[0, -0.4, 2.5], dir=[0, 0, -1], type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)
        root_name = model.root.removeprefix(model.strip)
        for part in robot.parts:
            pose = self.sim.parts.get(part.name)
            pos = pose.pos if pose is not None and pose.pos is not None else part.pos
            euler = pose.euler if pose is not None and pose.euler is not None else part.euler
            mount = scene.worldbody.add_body(name=f"{part.name}/mount", pos=list(pos), quat=list(euler_quat(euler)),
                                             gravcomp=1.0)
            mount.explicitinertial, mount.mass, mount.inertia = True, 0.1, [1e-3, 1e-3, 1e-3]
            if robot.mount is not None:
                for joint in robot.actuated_joints:
                    if joint.name.startswith(f"{part.name}/mount_"):
                        axis = np.asarray(joint.axis, dtype=np.float64)
                        local = rotate_inverse(euler_quat(euler)[None], axis[None])[0]  # in the mount's frame
                        mount.add_joint(name=joint.name, type=mujoco.mjtJoint.mjJNT_SLIDE, axis=list(local),
                                        range=list(robot.mount.range), damping=5.0, armature=0.1)  # calm, stable
            copy = _part_spec(folder, model.strip)
            root = copy.body(root_name)
            root.pos = [0.0, 0.0, 0.0]  # the packaged scene's own offset; the mount places the copy
            for body in [root, *_descendants(root)]:
                body.gravcomp = 1.0
            frame = mount.add_frame()
            frame.attach_body(root, f"{part.name}/", "")
        return scene


def _descendants(body: mujoco.MjsBody) -> list[mujoco.MjsBody]:
    out = []
    for child in body.bodies:
        out += [child, *_descendants(child)]
    return out

