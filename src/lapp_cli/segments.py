"""Segments: rolling per-env capture of named state, and pair sampling for the labeller.

``SegmentBuffer`` keeps, for every env, the last ``segment_length`` policy steps of the variables it was
asked for (a ring buffer shared by all envs: every env records once per step).  It never returns a window
that spans a reset: ``end_episodes(done)`` is called after the step's state was recorded and before the
backend resets those envs; a finished env's last full window is kept for the current iteration, and its
counter restarts.

At the end of each PPO iteration ``end_iteration(it)`` gathers that iteration's windows (every env with a
full window, plus the windows of episodes that ended during the iteration) as the "latest" candidates,
and offers them to a bounded reservoir of everything seen ("full_process").  ``sample_pairs`` draws
pairs of distinct segments with a pair selector from ``PAIR_SELECTORS`` (built in: "latest" and
"full_process"; installed packages add more through the ``lapp.pair_selectors`` entry-point group) and
returns a ``PairSet`` (see ``lapp_cli.pairs``).

Torch tensors or numpy arrays go in, float32 numpy comes out.  The rolling per-step records (the ring, the
per-env step counters, the windows of episodes that ended this iteration) are kept where the state lives:
torch tensors on the state's device (``device``, or the first recorded tensor's) when tensors go in, so a
GPU rollout is not copied to the host every step; numpy when only numpy goes in (then torch is never
imported here).  They move to host numpy once per iteration, in ``end_iteration`` (and in
``windows``/``ready``, which are for callers outside the hot path).  Pairs, the pool and ``PairSet`` stay
numpy (the file format).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from lapp_cli.metrics import METRICS
from lapp_cli.pairs import PairSet
from lapp_cli.registry import Registry, close_match
from lapp_cli.spec.errors import SpecProblem

if TYPE_CHECKING:
    from lapp_cli.spec.models import TaskSpec

def to_numpy(x: Any) -> np.ndarray:
    """A float32 numpy copy of a torch tensor (any device) or array-like."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float32)


def done_ids(done: Any) -> np.ndarray:
    """Env ids from a bool mask or an id list (torch or numpy)."""
    if hasattr(done, "detach"):
        done = done.detach().cpu().numpy()
    d = np.asarray(done)
    return np.flatnonzero(d) if d.dtype == np.bool_ else d.astype(np.int64).ravel()


class _NumpyRecords:
    """Array operations of the rolling records on the host (numpy input only)."""

    device = None

    def zeros(self, shape: tuple[int, ...], integer: bool = False) -> np.ndarray:
        return np.zeros(shape, dtype=np.int64 if integer else np.float32)

    def values(self, x: Any) -> np.ndarray:
        return to_numpy(x)

    def envs(self, done: Any) -> tuple[np.ndarray, bool]:
        """(ids or mask, is_mask) from a bool mask or ids."""
        d = done.detach().cpu().numpy() if hasattr(done, "detach") else np.asarray(done)
        return (d, True) if d.dtype == np.bool_ else (d.astype(np.int64).ravel(), False)

    def nonzero(self, mask: np.ndarray) -> np.ndarray:
        return np.flatnonzero(mask)

    def restart(self, count: np.ndarray, envs: np.ndarray, is_mask: bool) -> None:
        count[envs] = 0

    def index(self, ids: np.ndarray) -> np.ndarray:
        return ids

    def arange(self, n: int) -> np.ndarray:
        return np.arange(n)

    def concat(self, parts: list[Any]) -> Any:
        return np.concatenate(parts)

    def host(self, x: Any) -> np.ndarray:
        return x


class _TorchRecords:
    """The same on a torch device: nothing here copies to the host except ``host``."""

    def __init__(self, device: Any) -> None:
        import torch

        self.torch = torch
        self.device = torch.device(device)

    def zeros(self, shape: tuple[int, ...], integer: bool = False) -> Any:
        t = self.torch
        return t.zeros(shape, dtype=t.long if integer else t.float32, device=self.device)

    def values(self, x: Any) -> Any:
        t = self.torch
        if isinstance(x, t.Tensor):
            return x.detach().to(self.device, t.float32)  # no copy for a float32 tensor already there
        return t.as_tensor(np.asarray(x, dtype=np.float32), device=self.device)

    def envs(self, done: Any) -> tuple[Any, bool]:
        t = self.torch
        d = done.detach().to(self.device) if isinstance(done, t.Tensor) else t.as_tensor(np.asarray(done),
                                                                                            device=self.device)
        return (d, True) if d.dtype == t.bool else (d.to(t.long).flatten(), False)

    def nonzero(self, mask: Any) -> Any:
        return mask.nonzero().flatten()

    def restart(self, count: Any, envs: Any, is_mask: bool) -> None:
        if is_mask:
            count.masked_fill_(envs, 0)  # a mask write: no wait for the device to count the envs
        else:
            count[envs] = 0

    def index(self, ids: np.ndarray) -> Any:
        return self.torch.as_tensor(ids, device=self.device)

    def arange(self, n: int) -> Any:
        return self.torch.arange(n, device=self.device)

    def concat(self, parts: list[Any]) -> Any:
        return self.torch.cat(parts)

    def host(self, x: Any) -> np.ndarray:
        return x.cpu().numpy()  # the once-per-iteration copy




def capture_names(spec: TaskSpec) -> list[str]:
    """State variables to record for a task: what the LLM sees, the predictor's inputs, what the scripted
    teacher's metrics read, and the action when the predictor uses it."""
    names: list[str] = [v.name for v in spec.state.llm] + list(spec.state.predictor)
    for crit in spec.teacher.criteria:
        for metric in (crit.metric, crit.gate):
            if metric is not None:
                names += list(METRICS.get(metric).requires)
    if spec.state.predictor_include_action:
        names.append("actions")
    return list(dict.fromkeys(names))


class SegmentBuffer:
    """Rolling capture of ``names`` for ``num_envs`` envs over the last ``segment_length`` steps."""

    def __init__(self, names: Sequence[str], num_envs: int, segment_length: int, *, dt: float,
                 pool_size: int = 20000, seed: int = 0, meta: Mapping[str, Any] | None = None,
                 device: Any | None = None) -> None:
        """``device``: the torch device the rolling records live on; None = the device of the first tensor
        recorded (numpy, on the host, when the first record holds no tensor)."""
        if segment_length < 1 or num_envs < 1:
            raise ValueError("segment_length and num_envs must be positive")
        self.names = list(dict.fromkeys(names))
        self.num_envs, self.T, self.dt = num_envs, segment_length, dt
        self.pool_size = pool_size
        self.meta = {"dt": dt, **dict(meta or {})}
        self.rng = np.random.default_rng(seed)
        self.next_pair_id = 0
        self._ops: _NumpyRecords | _TorchRecords | None = None if device is None else _TorchRecords(device)
        self._ring: dict[str, Any] = {}  # name -> (num_envs, T, *shape) float32, numpy or on the device
        self._pos = 0  # next ring slot to write
        self._count: Any = None  # (num_envs,) steps recorded since each env's reset
        self._finished: list[dict[str, Any]] = []  # windows of episodes ended this iteration
        self._finished_n = 0
        self.latest: dict[str, np.ndarray] = {}
        self.latest_iteration = -1
        self._pool: dict[str, np.ndarray] = {}
        self._pool_iteration = np.zeros(0, dtype=np.int64)
        self._pool_n = 0
        self.seen = 0  # segments ever offered to the pool

    @property
    def device(self) -> Any:
        """The torch device of the rolling records; None while on the host (numpy) or not yet known."""
        return None if self._ops is None else self._ops.device

    def _records(self, values: Mapping[str, Any] | None = None) -> _NumpyRecords | _TorchRecords:
        if self._ops is None:
            first = next((v for v in (values or {}).values() if hasattr(v, "detach")), None)
            self._ops = _TorchRecords(first.device) if first is not None else _NumpyRecords()
        if self._count is None:
            self._count = self._ops.zeros((self.num_envs,), integer=True)
        return self._ops

    # --- capture -------------------------------------------------------------------------------

    def record(self, state: Mapping[str, Any], actions: Any | None = None,
               extra: Mapping[str, Any] | None = None) -> None:
        """Store one policy step of every env. ``actions`` is stored as ``actions``; ``extra`` holds
        further named arrays (e.g. the policy observation) of shape (num_envs, ...).  Tensors are copied
        into the ring on their device, not through the host."""
        values = dict(state)
        if actions is not None:
            values["actions"] = actions
        values.update(extra or {})
        ops = self._records({n: values[n] for n in self.names if n in values})
        for name in self.names:
            if name not in values:
                raise KeyError(f"segment capture needs {name!r}, which the state does not hold "
                               f"(have: {', '.join(sorted(values))})")
            arr = ops.values(values[name])
            if arr.ndim == 1:
                arr = arr[:, None]
            if arr.shape[0] != self.num_envs:
                raise ValueError(f"{name!r} has {arr.shape[0]} envs, expected {self.num_envs}")
            ring = self._ring.get(name)
            if ring is None:
                ring = self._ring[name] = ops.zeros((self.num_envs, self.T, *arr.shape[1:]))
            ring[:, self._pos] = arr
        self._pos = (self._pos + 1) % self.T
        self._count += 1

    def ready(self) -> np.ndarray:
        """Boolean (num_envs,): envs whose current episode holds a full window (on the host)."""
        ops = self._records()
        return np.asarray(ops.host(self._count >= self.T))

    def _windows(self, ids: Any) -> dict[str, Any]:
        """Where the records are: the last T recorded steps of envs ``ids``, oldest first."""
        order = (self._pos + self._records().arange(self.T)) % self.T
        return {name: ring[ids][:, order] for name, ring in self._ring.items()}

    def windows(self, env_ids: Iterable[int] | np.ndarray) -> dict[str, np.ndarray]:
        """The last T recorded steps of ``env_ids``, oldest first: name -> (k, T, *shape), host numpy."""
        ids = np.asarray(list(env_ids) if not isinstance(env_ids, np.ndarray) else env_ids, dtype=np.int64)
        ops = self._records()
        return {name: ops.host(w) for name, w in self._windows(ops.index(ids)).items()}

    def end_episodes(self, done: Any) -> None:
        """Envs in ``done`` (a bool mask or env ids, torch or numpy) finished an episode with the step just
        recorded.  On a device nothing is copied to the host: a mask with no env set changes nothing."""
        ops = self._records()
        count = self._count
        envs, is_mask = ops.envs(done)
        if is_mask:
            full = ops.nonzero(envs & (count >= self.T))
        else:
            if envs.shape[0] == 0:
                return
            full = envs[count[envs] >= self.T]
        ops.restart(count, envs, is_mask)
        if full.shape[0]:
            self._finished.append(self._windows(full))
            self._finished_n += int(full.shape[0])
            if self._finished_n > 4 * self.num_envs:  # end_iteration not called for long: stay bounded
                merged = {k: ops.concat([p[k] for p in self._finished]) for k in self._finished[0]}
                keep = ops.index(self.rng.choice(self._finished_n, size=2 * self.num_envs, replace=False))
                self._finished = [{k: v[keep] for k, v in merged.items()}]
                self._finished_n = 2 * self.num_envs

    # --- per iteration -------------------------------------------------------------------------

    def end_iteration(self, iteration: int) -> int:
        """Close iteration ``iteration``: its windows become the "latest" candidates and are offered to the
        pool (the records' one move to the host per iteration). Returns how many candidates there are."""
        ops = self._records()
        ready = ops.nonzero(self._count >= self.T)
        parts = ([self._windows(ready)] if ready.shape[0] else []) + self._finished
        self._finished, self._finished_n = [], 0
        latest = {k: ops.host(ops.concat([p[k] for p in parts])) for k in parts[0]} if parts else {}
        self.latest, self.latest_iteration = latest, iteration
        if parts:
            self._offer_to_pool(self.latest, iteration)
        return self.latest_count

    def _offer_to_pool(self, segs: dict[str, np.ndarray], iteration: int) -> None:
        """Reservoir sampling (algorithm R, vectorised): every segment seen is equally likely to be kept."""
        n = next(iter(segs.values())).shape[0]
        if not self._pool:
            self._pool = {k: np.zeros((self.pool_size, *v.shape[1:]), dtype=np.float32) for k, v in segs.items()}
            self._pool_iteration = np.zeros(self.pool_size, dtype=np.int64)
        fill = min(n, self.pool_size - self._pool_n)  # free slots first
        src = np.arange(fill)
        dst = np.arange(self._pool_n, self._pool_n + fill)
        # then item number s (1-based over everything seen) replaces a random slot with chance size/s
        seen = self.seen + np.arange(fill + 1, n + 1)
        slots = np.floor(self.rng.random(n - fill) * seen).astype(np.int64)
        hit = slots < self.pool_size
        rest_src, rest_dst = np.arange(fill, n)[hit], slots[hit]
        # a slot hit twice in this batch keeps the later item, as the one-at-a-time algorithm would
        _, last = np.unique(rest_dst[::-1], return_index=True)
        rest_src, rest_dst = rest_src[::-1][last], rest_dst[::-1][last]
        src, dst = np.concatenate([src, rest_src]), np.concatenate([dst, rest_dst])
        for name, arr in segs.items():
            self._pool[name][dst] = arr[src]
        self._pool_iteration[dst] = iteration
        self._pool_n += fill
        self.seen += n

    @property
    def latest_count(self) -> int:
        return next(iter(self.latest.values())).shape[0] if self.latest else 0

    @property
    def pool_count(self) -> int:
        return self._pool_n

    @property
    def pool(self) -> dict[str, np.ndarray]:
        """The reservoir's segments: name -> (pool_count, T, *shape)."""
        return {k: v[: self._pool_n] for k, v in self._pool.items()}

    # --- pairs ---------------------------------------------------------------------------------

    def sample_pairs(self, num_pairs: int, source: str = "latest", iteration: int | None = None) -> PairSet:
        """Up to ``num_pairs`` pairs of two distinct segments, chosen by the pair selector named ``source``
        (``PAIR_SELECTORS``: "latest", "full_process" or a plug-in's).  With fewer than 2 candidates there
        are no pairs (an empty PairSet)."""
        segs, chosen = select(source, self, num_pairs)
        it = self.latest_iteration if iteration is None else iteration
        if len(chosen) == 0:
            empty = {name: np.zeros((0, 2, self.T, *ring.shape[2:]), dtype=np.float32)
                     for name, ring in self._ring.items()}
            return PairSet(empty, np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64),
                           np.zeros(0, dtype=np.float32), np.zeros((0, 4), dtype=np.int32), self._meta(source))
        pairs = {name: arr[chosen] for name, arr in segs.items()}
        ids = np.arange(self.next_pair_id, self.next_pair_id + len(chosen), dtype=np.int64)
        self.next_pair_id += len(chosen)
        return PairSet.new(pairs, ids, it, self._meta(source))

    def _meta(self, source: str) -> dict[str, Any]:
        return {**self.meta, "segment_length": self.T, "source": source}


# --- pair selectors -----------------------------------------------------------------------------------
# ``fn(buffer, num_pairs) -> (segments, chosen)``: candidate segments name -> (n, T, ...) and the (P, 2)
# indices into them of each pair's two segments (P <= num_pairs; none when there are too few candidates).

PAIR_SELECTORS = Registry("pair selector")


def random_pairs(rng: np.random.Generator, n: int, num_pairs: int) -> np.ndarray:
    """(P, 2) indices of ``num_pairs`` random pairs of two distinct items of ``n``: no item twice when
    2·num_pairs <= n, else an item may be in several pairs (never twice in one); (0, 2) when n < 2."""
    if n < 2 or num_pairs < 1:
        return np.zeros((0, 2), dtype=np.int64)
    if 2 * num_pairs <= n:
        return rng.choice(n, size=2 * num_pairs, replace=False).reshape(num_pairs, 2)
    return np.stack([rng.choice(n, size=2, replace=False) for _ in range(num_pairs)])


@PAIR_SELECTORS.register()
def latest(buffer: SegmentBuffer, num_pairs: int) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Random pairs of the last iteration's segments (the paper's default)."""
    return buffer.latest, random_pairs(buffer.rng, buffer.latest_count, num_pairs)


@PAIR_SELECTORS.register()
def full_process(buffer: SegmentBuffer, num_pairs: int) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Random pairs of a uniform reservoir of every segment seen in the run (prompt.pool_size of them)."""
    return buffer.pool, random_pairs(buffer.rng, buffer.pool_count, num_pairs)


PAIR_SELECTORS.accept_plugins("lapp.pair_selectors")


def select(name: str, buffer: SegmentBuffer, num_pairs: int) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Run pair selector ``name`` and check what it returns.  ``ValueError`` for an unknown name or a bad answer."""
    if name not in PAIR_SELECTORS:
        raise ValueError(f"unknown pair source {name!r}{close_match(name, PAIR_SELECTORS)}; expected one of "
                         f"{', '.join(PAIR_SELECTORS)}")
    entry = PAIR_SELECTORS.get(name)
    segs, chosen = entry.fn(buffer, num_pairs, **entry.params)
    chosen = np.asarray(chosen)
    n = next(iter(segs.values())).shape[0] if segs else 0
    if chosen.size == 0:
        return segs, np.zeros((0, 2), dtype=np.int64)
    if (chosen.ndim != 2 or chosen.shape[1] != 2 or not np.issubdtype(chosen.dtype, np.integer)
            or chosen.min() < 0 or chosen.max() >= n or (chosen[:, 0] == chosen[:, 1]).any()):
        raise ValueError(f"pair selector {name!r} ({entry.source}) returned {chosen.shape} indices; expected "
                         f"(P, 2) integers below {n}, two different segments per pair")
    return segs, chosen


def buffer_for(spec: TaskSpec, num_envs: int | None = None, extra_names: Sequence[str] = (),
               device: Any | None = None) -> SegmentBuffer:
    """A SegmentBuffer set up from a task spec (records on ``device``; None = where the state is)."""
    return SegmentBuffer(capture_names(spec) + list(extra_names), num_envs or spec.sim.num_envs,
                         spec.prompt.segment_length, dt=spec.sim.policy_dt, pool_size=spec.prompt.pool_size,
                         seed=spec.sim.seed, meta={"task": spec.task.name}, device=device)


def problems(spec: TaskSpec) -> list[SpecProblem]:
    """``preference.sampling`` names an installed pair selector."""
    sampling = spec.preference.sampling
    if sampling in PAIR_SELECTORS:
        return []
    return [SpecProblem(("preference", "sampling"), f"unknown pair selector {sampling!r}"
                        f"{close_match(sampling, PAIR_SELECTORS)}; installed: {', '.join(PAIR_SELECTORS)}")]
