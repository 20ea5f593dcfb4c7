"""Export the actor for deployment: one ONNX or TorchScript file taking any batch, plus a JSON beside it.

The exported module is rsl_rl's own inference copy of the actor (observation normaliser, MLP, mean
action), so it computes exactly what ``lapp eval`` runs.  Observations must be built as the JSON says:
entry by entry in layout order, each ``value * scale``, no noise.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from lapp_cli.io import atomic_write_text

if TYPE_CHECKING:
    from lapp_cli.evaluation.policy import LoadedPolicy

Format = Literal["onnx", "torchscript"]
SUFFIX = {"onnx": ".onnx", "torchscript": ".pt"}


def description_path(model: Path) -> Path:
    """The JSON beside a model file: ``policy.onnx`` -> ``policy.onnx.json``."""
    return model.with_name(model.name + ".json")


def deploy_module(loaded: LoadedPolicy) -> Any:
    """The actor as a plain ``obs (B, D) -> actions (B, A)`` module in eval mode."""
    return loaded.policy.as_jit().eval()


def export_policy(loaded: LoadedPolicy, fmt: Format, out: Path) -> tuple[Path, Path]:
    """Write the model to ``out`` and its description to ``out`` with suffix .json; return both paths."""
    import torch

    module = deploy_module(loaded)
    obs_dim = loaded.env.obs_builder.dim
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    if fmt == "torchscript":
        with warnings.catch_warnings():  # deprecated in favour of torch.export, still what C++ runtimes load
            warnings.simplefilter("ignore", DeprecationWarning)
            torch.jit.script(module).save(str(tmp))
    elif fmt == "onnx":
        _export_onnx(module, obs_dim, tmp)
    else:
        raise ValueError(f"unknown export format {fmt!r}")
    tmp.replace(out)
    meta = description_path(out)
    atomic_write_text(meta, json.dumps(deployment_info(loaded, fmt, out), indent=2) + "\n")
    meta.chmod(0o644)  # a shareable artefact, like the model beside it
    return out, meta


def _export_onnx(module: Any, obs_dim: int, path: Path) -> None:
    """torch.export-based ONNX with a symbolic batch axis and the weights inside the one file."""
    import torch

    example = (torch.zeros(2, obs_dim),)  # batch 2, not 1: a size-1 axis would be specialised away
    quiet = logging.getLogger("torch.onnx")
    level = quiet.level
    quiet.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            torch.onnx.export(module, example, str(path), dynamo=True, external_data=False,
                              input_names=["obs"], output_names=["actions"], opset_version=18,
                              dynamic_shapes=({0: torch.export.Dim("batch")},), verbose=False)
    finally:
        quiet.setLevel(level)
    stray = path.with_name(path.name + ".data")
    if stray.exists():  # never leave weights outside the file
        stray.unlink()
        raise RuntimeError("the ONNX exporter wrote external weights; the export is not one file")


def deployment_info(loaded: LoadedPolicy, fmt: Format, out: Path) -> dict[str, Any]:
    """Everything a robot-side runner needs to feed the model and turn its output into joint targets."""
    spec, backend = loaded.trained, loaded.env.backend
    sim, control = spec.sim, spec.sim.control
    robot = backend.robot
    joints = [j.name for j in robot.actuated_joints]
    layout = []
    for term, (name, start, size, scale) in zip(spec.observation.policy, loaded.env.obs_builder.layout, strict=True):
        var = loaded.env.schema[name]
        layout.append({"name": name, "start": start, "size": size, "scale": scale, "shape": list(var.shape),
                       "unit": var.unit, "frame": var.frame, "components": list(var.labels),
                       "description": var.description, "training_noise": term.noise})
    default = [float(x) for x in backend.default_joint_pos]
    return {
        "format": fmt,
        "file": out.name,
        "task": spec.task.name,
        "run": loaded.run.label,
        "checkpoint": loaded.iteration,
        "input": {"name": "obs", "shape": ["batch", loaded.env.obs_builder.dim], "dtype": "float32"},
        "output": {"name": "actions", "shape": ["batch", loaded.env.num_actions], "dtype": "float32"},
        "observation": {
            "dim": loaded.env.obs_builder.dim,
            "layout": layout,
            "build": "concatenate the entries in layout order, each flattened and multiplied by its scale; "
                     "no noise at deployment",
            "normalization": "inside the model" if spec.ppo.empirical_normalization else "none",
        },
        "action": {
            "dim": loaded.env.num_actions,
            "joint_order": joints,
            "scale": control.action_scale,
            "clip": control.clip_actions,
            "to_joint_target": "q_target = default_joint_pos + scale * clip(action, -clip, clip)",
        },
        "default_joint_pos": dict(zip(joints, default, strict=True)),
        "default_joint_pos_list": default,
        "pd_gains": {"kp": control.kp, "kd": control.kd,
                     "law": "tau = kp * (q_target - q) - kd * qd, clipped to the torque limits",
                     "torque_limits": {j.name: j.torque_limit for j in robot.actuated_joints}},
        "control": {"rate_hz": 1.0 / sim.policy_dt, "policy_dt": sim.policy_dt, "physics_dt": sim.dt,
                    "decimation": sim.decimation},
        "commands": {"enabled": sim.commands.enabled, "lin_vel_x": list(sim.commands.lin_vel_x),
                     "lin_vel_y": list(sim.commands.lin_vel_y), "ang_vel_yaw": list(sim.commands.ang_vel_yaw)},
        "robot": robot.name,
    }
