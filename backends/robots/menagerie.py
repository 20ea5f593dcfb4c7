"""``robot = "menagerie:<name>"``: read a MuJoCo Menagerie model's numbers into our robot description.

Only the numbers are taken (bodies, inertias, joints, torque limits, collision primitives and their contact
settings); the simulated model is then generated like our own, so sensors, PD actuators and terrains are
the same.  Needs the ``mujoco-menagerie`` package; the default robot ``go2`` needs nothing.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import mujoco
import numpy as np
from lapp_backends.robots import Body, ContactParams, Geom, Joint, Robot

_TYPES = {int(mujoco.mjtGeom.mjGEOM_BOX): ("box", 3), int(mujoco.mjtGeom.mjGEOM_CYLINDER): ("cylinder", 2),
          int(mujoco.mjtGeom.mjGEOM_SPHERE): ("sphere", 1)}
LEGS = ("FL", "FR", "RL", "RR")


def load_menagerie_robot(name: str) -> Robot:
    try:
        import mujoco_menagerie  # type: ignore[import-not-found]
    except ImportError:
        raise RuntimeError(
            f"robot 'menagerie:{name}' needs the mujoco-menagerie package, which is not installed "
            "(pip install mujoco-menagerie); the built-in robot 'go2' works offline") from None
    entry = mujoco_menagerie.get(name)
    return robot_from_model(entry.model(entry.default_model), name)


def _t(values: Any) -> Any:
    return tuple(float(v) for v in np.asarray(values).ravel())


def _contact(model: mujoco.MjModel, g: int) -> ContactParams:
    return ContactParams(friction=_t(model.geom_friction[g]), condim=int(model.geom_condim[g]),
                         margin=float(model.geom_margin[g]), solref=_t(model.geom_solref[g]),
                         solimp=_t(model.geom_solimp[g][:3]), priority=int(model.geom_priority[g]))


def _torque_limit(model: mujoco.MjModel, joint: int) -> float:
    for a in range(model.nu):
        if model.actuator_trnid[a, 0] != joint:
            continue
        if model.actuator_forcelimited[a]:
            return float(np.abs(model.actuator_forcerange[a]).max())
        if model.actuator_ctrllimited[a]:
            return float(np.abs(model.actuator_ctrlrange[a]).max() * abs(model.actuator_gear[a, 0]))
    raise ValueError(f"joint {model.joint(joint).name!r} has no force- or control-limited actuator")


def _leg_groups(joints: list[str]) -> dict[str, tuple[str, ...]]:
    """The Go2's joint groups (hip_left ... calf) by the joints' FL_hip_joint style names."""
    def pick(part: str, legs: str) -> tuple[str, ...]:
        return tuple(j for j in joints if j[:2] in legs.split() and j.split("_")[1] == part)

    return {"hip_left": pick("hip", "FL RL"), "hip_right": pick("hip", "FR RR"),
            "thigh_front": pick("thigh", "FL FR"), "thigh_rear": pick("thigh", "RL RR"),
            "calf": pick("calf", "FL FR RL RR")}


def robot_from_model(model: mujoco.MjModel, name: str, source: Path | None = None) -> Robot:
    """A legged robot description (legs FL FR RL RR: *_hip, *_thigh, *_calf bodies, sphere feet)."""
    bodies, feet = [], []
    foot_contact = body_contact = None
    for b in range(1, model.nbody):
        bname = model.body(b).name
        geoms = []
        for g in range(model.geom_bodyid.size):
            if model.geom_bodyid[g] != b or not (model.geom_contype[g] or model.geom_conaffinity[g]):
                continue
            kind = _TYPES.get(int(model.geom_type[g]))
            if kind is None:
                raise ValueError(f"collision geom {g} of {bname!r} is not a box, cylinder or sphere")
            is_foot = kind[0] == "sphere" and bname.endswith("_calf")
            gname = model.geom(g).name or f"{bname}_geom{len(geoms)}"
            contact = _contact(model, g)
            geoms.append(Geom(name=gname, type=kind[0], size=_t(model.geom_size[g][:kind[1]]),
                              pos=_t(model.geom_pos[g]), quat=_t(model.geom_quat[g]), contact=contact,
                              is_foot=is_foot))
            if is_foot:
                feet.append(gname)
                foot_contact = foot_contact or contact
            else:
                body_contact = body_contact or contact
        joint = None
        if model.body_jntnum[b] == 1:
            j = int(model.body_jntadr[b])
            if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
                joint = Joint(name=model.joint(j).name or "floating_base", type="free")
            else:
                dof = int(model.jnt_dofadr[j])
                joint = Joint(name=model.joint(j).name, type="hinge", axis=_t(model.jnt_axis[j]),
                              range=_t(model.jnt_range[j]), torque_limit=_torque_limit(model, j),
                              damping=float(model.dof_damping[dof]), armature=float(model.dof_armature[dof]),
                              frictionloss=float(model.dof_frictionloss[dof]))
        elif model.body_jntnum[b] > 1:
            raise ValueError(f"body {bname!r} has several joints")
        parent = int(model.body_parentid[b])
        bodies.append(Body(name=bname, parent="world" if parent == 0 else model.body(parent).name,
                           pos=_t(model.body_pos[b]), quat=_t(model.body_quat[b]),
                           mass=float(model.body_mass[b]), inertial_pos=_t(model.body_ipos[b]),
                           inertial_quat=_t(model.body_iquat[b]), inertia=_t(model.body_inertia[b]),
                           joint=joint, geoms=tuple(geoms)))
    names = [b.name for b in bodies]
    hinges = [b.joint.name for b in bodies if b.joint is not None and b.joint.type == "hinge"]
    if foot_contact is None or body_contact is None or len(feet) != 4:
        raise ValueError(f"{name}: expected four sphere feet on *_calf bodies, found {feet}")
    home = np.zeros(len(hinges))
    if model.nkey:
        key = next((k for k in range(model.nkey) if model.key(k).name == "home"), 0)
        home = model.key_qpos[key][-len(hinges):]
    return Robot(
        name=name, base=names[0], feet=tuple(feet), hips=tuple(f"{leg}_hip" for leg in LEGS),
        thighs=tuple(f"{leg}_thigh" for leg in LEGS), calves=tuple(f"{leg}_calf" for leg in LEGS),
        base_height=float(model.body_pos[1][2]), target_base_height=0.34,
        default_joint_pos={j: float(v) for j, v in zip(hinges, home, strict=True)}, bodies=tuple(bodies),
        joint_groups=_leg_groups(hinges),
        foot_contact=foot_contact, body_contact=body_contact, source=source or Path())
