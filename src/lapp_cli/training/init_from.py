"""Warm starts: a new run whose policy begins as another run's checkpoint (``train.init_from``).

Copied: the actor, which in rsl_rl holds the action noise and the observation normaliser too, and the
critic when ``train.init_critic``.  Not copied: the optimizer, the iteration count, the predictor, the
dataset and the pairs; the new run learns its own reward from iteration 0 (a jump policy becomes the start
of a backflip, a plane policy the start of a slippery floor).

The two specs' layouts are compared before anything is loaded: a policy fed another observation order or
scale, or driving its joints in other units, loads without error and then acts as noise.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lapp_backends.robots import default_joint_angles, resolve_robot

from lapp_cli.io import load_tensors
from lapp_cli.spec.errors import SpecError
from lapp_cli.spec.models import ObsTerm, TaskSpec
from lapp_cli.state import schema_for
from lapp_cli.training.rundir import RunDir, load_runner_state
from lapp_cli.validate import load_task

KEY = "train.init_from"


@dataclass(frozen=True)
class InitSource:
    run: RunDir
    checkpoint: Path
    spec: TaskSpec  # the source run's own spec
    note: str | None = None  # why ``latest`` is not simply the newest folder (a damaged one skipped)

    @property
    def recorded(self) -> str:
        """What the new run's spec keeps: the source folder, absolute (``zoo:NAME`` for a zoo entry), and the
        checkpoint it started from."""
        return f"{self.run.reference}:{int(self.checkpoint.name)}"


def split_source(value: str) -> tuple[str, str]:
    """'RUN:250' -> ('RUN', '250'); 'RUN' and 'RUN:latest' -> ('RUN', 'latest')."""
    run, sep, which = value.rpartition(":")
    if sep and run and (which.isdigit() or which == "latest"):
        return run, which
    return value, "latest"


def find_source(value: str, root: str | Path = "runs") -> InitSource:
    """The run and complete checkpoint ``value`` names (``latest`` as a run: the newest under ``root``)."""
    run_text, which = split_source(value)
    try:
        run = RunDir.find(run_text, root=root)
        checkpoint, note = run.select_checkpoint(which)
        spec = load_task(run.spec_file, from_run=True)
    except SpecError as exc:
        where = ": ".join(part for part in (exc.file, exc.key) if part)
        raise SpecError(None, KEY, f"{value!r}: {where + ': ' if where else ''}{exc.message}") from None
    return InitSource(run, checkpoint, spec, note)


def _obs_layout(terms: list[ObsTerm], robot: str) -> list[tuple[str, int, float]]:
    schema = schema_for(robot)
    return [(t.name, schema[t.name].size if t.name in schema else 0, float(t.scale)) for t in terms]


def layout_sizes(spec: TaskSpec) -> tuple[int, int, int]:
    """The values the actor and the critic take and the actions the actor gives, by ``spec``'s layout."""
    critic = spec.observation.critic or spec.observation.policy
    return (sum(size for _, size, _ in _obs_layout(spec.observation.policy, spec.sim.robot)),
            sum(size for _, size, _ in _obs_layout(critic, spec.sim.robot)),
            schema_for(spec.sim.robot)["actions"].size)


def describe_layout(spec: TaskSpec, critic: bool = False) -> str:
    """``spec``'s layout in one phrase: each observation term with its value count, and the actions."""
    obs, critic_obs, actions = layout_sizes(spec)
    terms = ", ".join(f"{name} {size}" for name, size, _ in _obs_layout(spec.observation.policy, spec.sim.robot))
    text = f"observation.policy {terms} ({obs} values), {actions} actions ({spec.sim.robot})"
    if critic:
        text += (f", observation.critic {critic_obs} values, ppo.actor_hidden {list(spec.ppo.actor_hidden)}, "
                 f"ppo.critic_hidden {list(spec.ppo.critic_hidden)}")
    return text


def _layout_difference(kind: str, there: list[tuple[str, int, float]], here: list[tuple[str, int, float]]
                       ) -> str | None:
    """The first way two observation layouts differ, in words; None when they are the same."""
    names_there, names_here = [n for n, _, _ in there], [n for n, _, _ in here]
    missing = [n for n in names_there if n not in names_here]
    extra = [n for n in names_here if n not in names_there]
    if missing or extra:
        parts = ([f"the source also has {', '.join(missing)}"] if missing else []) + \
                ([f"this task also has {', '.join(extra)}"] if extra else [])
        return f"{kind} terms differ ({'; '.join(parts)})"
    if names_there != names_here:
        return f"{kind} order differs (source: {', '.join(names_there)}; here: {', '.join(names_here)})"
    for (name, size_a, scale_a), (_, size_b, scale_b) in zip(there, here, strict=True):
        if size_a != size_b:
            return f"{kind}.{name} has {size_a} values in the source, {size_b} here"
        if scale_a != scale_b:
            return f"{kind}.{name} scale is {scale_a:g} in the source, {scale_b:g} here"
    return None


def layout_differences(source: TaskSpec, target: TaskSpec, critic: bool) -> list[str]:
    """Every reason the source's networks cannot drive ``target``'s env as they drove their own."""
    out: list[str] = []
    if source.sim.robot != target.sim.robot:
        return [f"sim.robot is {source.sim.robot!r} in the source, {target.sim.robot!r} here"]
    actions = schema_for(target.sim.robot)["actions"].size
    scale_a, scale_b = source.sim.control.action_scale, target.sim.control.action_scale
    if scale_a != scale_b:
        out.append(f"sim.control.action_scale is {scale_a:g} in the source, {scale_b:g} here "
                   f"(the {actions} actions would mean other joint targets)")
    clip_a, clip_b = source.sim.control.clip_actions, target.sim.control.clip_actions
    if clip_a != clip_b:
        out.append(f"sim.control.clip_actions is {clip_a:g} in the source, {clip_b:g} here")
    moved = _moved_joints(source, target)
    if moved:  # joint targets and joint_pos_rel are both offsets from the default pose
        out.append(f"sim.init.default_joint_pos differs for {', '.join(moved)} (actions and joint_pos_rel are "
                   "offsets from it)")
    pairs = [("observation.policy", source.observation.policy, target.observation.policy)]
    if critic:
        pairs.append(("observation.critic", source.observation.critic or source.observation.policy,
                      target.observation.critic or target.observation.policy))
    for kind, there, here in pairs:
        why = _layout_difference(kind, _obs_layout(there, source.sim.robot), _obs_layout(here, target.sim.robot))
        if why:
            out.append(why)
    nets = ["actor_hidden", "activation", "empirical_normalization"] + (["critic_hidden"] if critic else [])
    for name in nets:
        a, b = getattr(source.ppo, name), getattr(target.ppo, name)
        if a != b:
            out.append(f"ppo.{name} is {a} in the source, {b} here")
    return out


def _moved_joints(source: TaskSpec, target: TaskSpec) -> list[str]:
    """The joints whose default angle (the robot's, with each spec's overrides) differs between the specs."""
    robot = resolve_robot(target.sim.robot)
    there = default_joint_angles(robot, source.sim.init.default_joint_pos)
    here = default_joint_angles(robot, target.sim.init.default_joint_pos)
    return [joint for joint in robot.joint_names if abs(there[joint] - here[joint]) > 1e-9]


def check_fits(source: InitSource, target: TaskSpec) -> None:
    """SpecError naming every layout difference (exit 2 in the CLI), before any run folder is created."""
    diffs = layout_differences(source.spec, target, target.train.init_critic)
    if diffs:
        raise SpecError(None, KEY, f"the policy of {source.recorded} does not fit this task: " + "; ".join(diffs)
                        + f" (source: {describe_layout(source.spec)}; this task: {describe_layout(target)})")


def check_readable(source: InitSource, critic: bool) -> None:
    """SpecError unless the source's policy file loads safely and holds the networks a warm start copies:
    checked before the new run's folder exists, so a damaged file leaves no empty run behind."""
    path = source.checkpoint / "policy.pt"
    saved = load_tensors(path, "policy checkpoint")
    for key in ("actor_state_dict",) + (("critic_state_dict",) if critic else ()):
        if not isinstance(saved.get(key), dict):
            raise SpecError(path, None, f"not an rsl_rl policy checkpoint (no {key!r})")


def load_initial_weights(runner: Any, source: InitSource, critic: bool) -> None:
    """The source checkpoint's actor (and critic) into ``runner``; optimizer and iteration stay fresh."""
    load_runner_state(runner, source.checkpoint / "policy.pt",
                      {"actor": True, "critic": critic, "optimizer": False, "iteration": False})
