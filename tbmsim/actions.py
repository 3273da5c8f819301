"""The paper's action codec (docs/model.md, section 7), the plan's JSON codec and the one
function that applies a plan.

A cutter's *target* says what happens to it: ``-1`` leave it, ``i`` (its own index) replace it,
``j < i`` move it to ``j`` (the cutter at ``j`` is taken out, ``i`` gets a new cutter), ``j > i`` an
invalid outward move (no change, counted and penalised as a moved cutter). The flat ``n*n``
vector encodes one row of ``n`` values per cutter: a row whose maximum is below 0.9 leaves the
cutter alone, otherwise its argmax is the target. Rows are applied from the outermost cutter
inwards, each on the state as already changed.

In JSON (the API's bodies, the service's database rows, its feedback export, and the trainer
reading that export) a plan is ``{"replace": [i, ...], "move": [{"from": i, "to": j}, ...]}``:
:func:`plan_to_json` and :func:`plan_from_json` are the one codec of that shape.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numba
import numpy as np

__all__ = [
    "ACT_THRESHOLD",
    "LEAVE",
    "Move",
    "Plan",
    "PlanError",
    "PlanOutcome",
    "apply_plan",
    "apply_targets",
    "decode",
    "decode_clear_targets",
    "decode_targets",
    "encode",
    "encode_targets",
    "moves_to_json",
    "plan_from_json",
    "plan_to_json",
    "warm_up_kernels",
]

ACT_THRESHOLD = 0.9
LEAVE = -1


class PlanError(ValueError):
    """A plan an operator or a client asked for that breaks a rule of the codec."""

    def __init__(self, field: str, rule: str) -> None:
        super().__init__(f"{field}: {rule}")
        self.field = field
        self.rule = rule


@dataclass(frozen=True, order=True)
class Move:
    """Take the cutter at ``source`` to position ``target`` (nearer the centre: target < source)."""

    source: int
    target: int

    @property
    def outward(self) -> bool:
        return self.target > self.source


@dataclass(frozen=True)
class Plan:
    """What to do at one cutterhead entry: cutters to replace and cutters to move."""

    replace: tuple[int, ...] = ()
    moves: tuple[Move, ...] = ()

    def __post_init__(self) -> None:
        # Canonical order so that equal plans compare equal however they were built.
        object.__setattr__(self, "replace", tuple(sorted(int(i) for i in self.replace)))
        object.__setattr__(
            self, "moves", tuple(sorted(Move(int(m.source), int(m.target)) for m in self.moves))
        )

    @classmethod
    def from_sorted(cls, replace: tuple[int, ...], moves: tuple[Move, ...] = ()) -> Plan:
        """A plan from fields already in canonical form (Python ints, ascending; moves as
        ascending ``Move``s), taken as they are: the rules and the decoder build plans per
        request in that form, and canonicalising them again costs more than building them."""
        plan = object.__new__(cls)
        object.__setattr__(plan, "replace", replace)
        object.__setattr__(plan, "moves", moves)
        return plan

    @classmethod
    def build(
        cls, replace: Iterable[int] = (), moves: Iterable[tuple[int, int] | Move] = ()
    ) -> Plan:
        return cls(
            tuple(replace),
            tuple(m if isinstance(m, Move) else Move(int(m[0]), int(m[1])) for m in moves),
        )

    @property
    def is_empty(self) -> bool:
        """True when the plan does not enter the cutterhead."""
        return not self.replace and not self.moves

    @property
    def acted_on(self) -> tuple[int, ...]:
        if not self.moves:
            return self.replace  # sorted and unique already
        return tuple(sorted({*self.replace, *(m.source for m in self.moves)}))

    def validate(self, n_cutters: int) -> None:
        """Raise :class:`PlanError` unless the plan can be carried out and encoded."""
        for i in self.replace:
            if not 0 <= i < n_cutters:
                raise PlanError("replace", f"cutter index {i} is outside 0..{n_cutters - 1}")
        if len(set(self.replace)) != len(self.replace):
            raise PlanError("replace", "a cutter is listed more than once")
        sources = [m.source for m in self.moves]
        for m in self.moves:
            for name, idx in (("from", m.source), ("to", m.target)):
                if not 0 <= idx < n_cutters:
                    raise PlanError(
                        f"move.{name}", f"cutter index {idx} is outside 0..{n_cutters - 1}"
                    )
            if m.target == m.source:
                raise PlanError(
                    "move", f"cutter {m.source} cannot be moved onto itself (replace it)"
                )
            if m.outward:
                raise PlanError(
                    "move",
                    f"cutter {m.source} -> {m.target} is an outward move; cutters only move inward",
                )
        if len(set(sources)) != len(sources):
            raise PlanError("move", "a cutter is moved more than once")
        both = sorted(set(sources) & set(self.replace))
        if both:
            raise PlanError("move", f"cutter {both[0]} is both replaced and moved")

    def to_targets(self, n_cutters: int) -> np.ndarray:
        """Per-cutter targets (``-1`` leave, ``i`` replace, ``j`` move to ``j``)."""
        targets = np.full(n_cutters, LEAVE, dtype=np.intp)
        targets[list(self.replace)] = list(self.replace)
        for m in self.moves:
            targets[m.source] = m.target
        return targets

    @classmethod
    def from_targets(cls, targets: Sequence[int] | np.ndarray) -> Plan:
        targets = np.asarray(targets)
        acted = np.flatnonzero(targets != LEAVE)
        goes_to = targets[acted]
        own = goes_to == acted
        # Ascending sources, each at most once: already the canonical order.
        moves = tuple(map(Move, acted[~own].tolist(), goes_to[~own].tolist()))
        return cls.from_sorted(tuple(acted[own].tolist()), moves)


def moves_to_json(moves: Iterable[Move]) -> list[dict[str, int]]:
    """Moves in the API's JSON shape, ``[{"from": i, "to": j}, ...]``."""
    return [{"from": m.source, "to": m.target} for m in moves]


def plan_to_json(plan: Plan) -> dict[str, list[Any]]:
    """A plan in the API's JSON shape, ``{"replace": [...], "move": [{"from", "to"}, ...]}``."""
    return {"replace": list(plan.replace), "move": moves_to_json(plan.moves)}


def plan_from_json(data: Mapping[str, Any], where: str = "plan") -> Plan:
    """The plan of a JSON mapping shaped as :func:`plan_to_json` writes it (a missing list is
    empty); anything else is a :class:`PlanError` naming ``where``. Only the shape is checked
    here; whether the plan can be carried out on a cutterhead is :meth:`Plan.validate`'s."""
    replace, moves = data.get("replace", []), data.get("move", [])
    if not isinstance(replace, list) or not isinstance(moves, list):
        raise PlanError(where, "replace and move must be lists")
    pairs = []
    for move in moves:
        if not isinstance(move, Mapping) or set(move) != {"from", "to"}:
            raise PlanError(f"{where}.move", 'each move must be {"from": i, "to": j}')
        pairs.append((move["from"], move["to"]))
    for index in [*replace, *(v for pair in pairs for v in pair)]:
        if isinstance(index, bool) or not isinstance(index, int):
            raise PlanError(where, f"cutter index {index!r} is not an integer")
    return Plan.build(replace, pairs)


@dataclass(frozen=True)
class PlanOutcome:
    """The state after a plan and what the plan did, as the reward needs it."""

    state: np.ndarray
    replaced: list[int] = field(default_factory=list)
    moved_inward: list[int] = field(default_factory=list)
    moved_wrong: list[int] = field(default_factory=list)

    @property
    def moved(self) -> list[int]:
        """Sources of all moves, inward and wrong together (sorted)."""
        return sorted(self.moved_inward + self.moved_wrong)

    @property
    def acted(self) -> bool:
        return bool(self.replaced or self.moved_inward or self.moved_wrong)


def decode_targets(action: np.ndarray, n_cutters: int) -> np.ndarray:
    """Per-cutter targets from the flat ``n*n`` action vector; never fails on its values.

    Each row's first maximum, where it reaches the threshold (docs/model.md, 7.2); a row holding
    NaN leaves the cutter alone (numpy's argmax lands on the NaN, which never reaches it).
    Compared in the action's own precision, so a float32 0.9 counts as reaching 0.9. One
    compiled pass, the environment step's own row rule (``_row_target``)."""
    flat = np.ascontiguousarray(_float_action(action))
    if flat.shape[0] != n_cutters * n_cutters:
        raise ValueError(f"action: expected {n_cutters * n_cutters} values, got {flat.shape[0]}")
    targets = np.empty(n_cutters, dtype=np.intp)
    _decode_targets_kernel(flat, flat.dtype.type(ACT_THRESHOLD), targets)
    return targets


def _float_action(action: np.ndarray) -> np.ndarray:
    """The action as a flat float32 or float64 array (its own precision when it is one of
    those, so that a float32 0.9 counts as reaching 0.9; anything else as float64)."""
    flat = np.asarray(action).reshape(-1)
    if flat.dtype != np.float32 and flat.dtype != np.float64:
        flat = flat.astype(np.float64)
    return flat


def decode(action: np.ndarray, n_cutters: int | None = None) -> Plan:
    """The plan an action vector stands for (outward moves kept, so they can be counted)."""
    action = np.asarray(action)
    if n_cutters is None:
        n_cutters = int(round(np.sqrt(action.size)))
    return Plan.from_targets(decode_targets(action, n_cutters))


def encode(plan: Plan, n_cutters: int) -> np.ndarray:
    """The flat ``n*n`` float32 vector for a valid plan (raises :class:`PlanError` otherwise)."""
    plan.validate(n_cutters)
    action = np.full((n_cutters, n_cutters), -1.0, dtype=np.float32)
    targets = plan.to_targets(n_cutters)
    acted = np.flatnonzero(targets != LEAVE)
    action[acted, targets[acted]] = 1.0
    return action.reshape(-1)


def encode_targets(targets: np.ndarray) -> np.ndarray:
    """Plans as per-cutter targets (B, n) -> their flat encodings (B, n*n), float32: +1 at each
    acting row's target, -1 elsewhere (:func:`encode` for a batch, without the plan checks). The
    recipe's TD3 critic learns Q in this encoding and the service asks it in the same one."""
    targets = np.asarray(targets)
    batch, n = targets.shape
    action = np.full((batch, n * n), -1.0, dtype=np.float32)
    rows, cutters = np.nonzero(targets != LEAVE)
    action[rows, cutters * n + targets[rows, cutters]] = 1.0
    return action


def apply_targets(state: np.ndarray, targets: np.ndarray) -> PlanOutcome:
    """Apply per-cutter targets from the outermost cutter inwards to a copy of ``state``."""
    new_state, replaced, sources, _, wrong, _ = apply_targets_fast(state, targets)
    return PlanOutcome(new_state, replaced, sources, wrong)


def apply_targets_fast(
    original: np.ndarray, targets: np.ndarray
) -> tuple[np.ndarray, list[int], list[int], list[int], list[int], list[int]]:
    """:func:`apply_targets` without the result object: ``(state after, replaced, inward-moved
    sources, their targets, wrongly moved sources, all move sources)``, each list ascending."""
    original = np.ascontiguousarray(original, dtype=np.float64)
    targets = np.ascontiguousarray(targets, dtype=np.int64)
    n = original.shape[0]
    if targets.shape != (n,):
        raise ValueError(f"targets: expected {n} values, one per cutter, got {targets.shape}")
    after = np.empty(n)
    record = np.empty(5 * n, dtype=np.int64)
    counts = _apply_targets_kernel(targets, original, after, record)
    return (after, *_record_lists(record, n, counts))


def decode_and_apply(
    action: np.ndarray, state: np.ndarray
) -> tuple[np.ndarray, list[int], list[int], list[int], list[int], list[int]]:
    """``apply_targets_fast(state, decode_targets(action, n))`` in one compiled pass, for the
    environment's step: no intermediate targets array, no Python loop over the rows. Returns
    the same six values."""
    flat = np.ascontiguousarray(_float_action(action))
    n = state.shape[0]
    if flat.shape[0] != n * n:
        raise ValueError(f"action: expected {n * n} values, got {flat.shape[0]}")
    after = np.empty(n)
    record = np.empty(5 * n, dtype=np.int64)
    counts = _decode_apply_kernel(
        flat, flat.dtype.type(ACT_THRESHOLD), np.ascontiguousarray(state, dtype=np.float64),
        after, record,
    )
    return (after, *_record_lists(record, n, counts))


def _record_lists(
    record: np.ndarray, n: int, counts: tuple[int, int, int]
) -> tuple[list[int], list[int], list[int], list[int], list[int]]:
    """The kernels' record as lists: replaced, inward sources, their targets, wrong sources and
    all move sources (inward and wrong together)."""
    replaced, inward, wrong = counts
    return (
        record[n - replaced : n].tolist(),
        record[2 * n - inward : 2 * n].tolist(),
        record[3 * n - inward : 3 * n].tolist(),
        record[4 * n - wrong : 4 * n].tolist(),
        record[5 * n - inward - wrong : 5 * n].tolist(),
    )


# The kernels apply the rows one by one from the outermost cutter inwards, exactly as docs/model.md
# (7.3) words it, compiled so that a stroke costs one call instead of a Python loop over the rows or
# some thirty small numpy operations. ``record`` holds five regions of n: replaced cutters,
# inward-move sources, their targets, wrong-move sources and all move sources, each filled from
# its end so that the used tail is ascending. They return how many of each kind there were.


@numba.njit(cache=True, nogil=True)
def _apply_row(i, target, after, record, counts):  # pragma: no cover - compiled
    n = after.shape[0]
    if target == i:
        after[i] = 1.0
        counts[0] += 1
        record[n - counts[0]] = i
    elif 0 <= target < i:
        after[target] = after[i]
        after[i] = 1.0
        counts[1] += 1
        record[2 * n - counts[1]] = i
        record[3 * n - counts[1]] = target
        record[5 * n - counts[1] - counts[2]] = i
    elif target > i:
        counts[2] += 1
        record[4 * n - counts[2]] = i
        record[5 * n - counts[1] - counts[2]] = i


@numba.njit(cache=True, nogil=True)
def _apply_targets_kernel(targets, state, after, record):  # pragma: no cover - compiled
    after[:] = state
    counts = np.zeros(3, dtype=np.int64)
    for i in range(state.shape[0] - 1, -1, -1):
        _apply_row(i, targets[i], after, record, counts)
    return counts[0], counts[1], counts[2]


@numba.njit(cache=True, nogil=True, inline="always")
def _row_target(action, base, n, threshold):  # pragma: no cover - compiled
    """The target of the row starting at ``base``: its first maximum if that reaches the
    threshold, else -1 (LEAVE)."""
    # Branch-free maximum first, in four independent running maxima so that the compare
        # latency overlaps (a plain running argmax mispredicts on most rows of a random agent
        # output); only a row that reaches the threshold is searched for its first maximum. The
        # maximum of finite values does not depend on the order it is taken in. A NaN anywhere
        # in the row leaves the cutter alone: numpy's argmax lands on the first NaN, and NaN
        # never reaches the threshold.
    m0 = m1 = m2 = m3 = action[base]
    has_nan = m0 != m0
    j = 1
    while j + 4 <= n:
        v0 = action[base + j]
        v1 = action[base + j + 1]
        v2 = action[base + j + 2]
        v3 = action[base + j + 3]
        m0 = v0 if v0 > m0 else m0
        m1 = v1 if v1 > m1 else m1
        m2 = v2 if v2 > m2 else m2
        m3 = v3 if v3 > m3 else m3
        has_nan |= (v0 != v0) | (v1 != v1) | (v2 != v2) | (v3 != v3)
        j += 4
    while j < n:
        v0 = action[base + j]
        m0 = v0 if v0 > m0 else m0
        has_nan |= v0 != v0
        j += 1
    m0 = m1 if m1 > m0 else m0
    m2 = m3 if m3 > m2 else m2
    best_v = m2 if m2 > m0 else m0
    if has_nan or not best_v >= threshold:
        return -1
    best_j = 0
    while action[base + best_j] != best_v:
        best_j += 1
    return best_j


@numba.njit(cache=True, nogil=True)
def _decode_apply_kernel(action, threshold, state, after, record):  # pragma: no cover - compiled
    n = state.shape[0]
    after[:] = state
    counts = np.zeros(3, dtype=np.int64)
    for i in range(n - 1, -1, -1):
        target = _row_target(action, i * n, n, threshold)
        if target >= 0:
            _apply_row(i, target, after, record, counts)
    return counts[0], counts[1], counts[2]


@numba.njit(cache=True, nogil=True)
def _decode_targets_kernel(action, threshold, targets):  # pragma: no cover - compiled
    n = targets.shape[0]
    for i in range(n):
        targets[i] = _row_target(action, i * n, n, threshold)


@numba.njit(cache=True, nogil=True)
def _clear_targets_kernel(action, threshold, close_call, targets):  # pragma: no cover - compiled
    n = targets.shape[0]
    for i in range(n):
        base = i * n
        best = -np.inf
        second = -np.inf
        for j in range(n):
            v = action[base + j]
            if v != v:
                return False
            if v > best:
                second = best
                best = v
            elif v > second:
                second = v
        if not np.isfinite(best) or abs(best - threshold) < close_call:
            return False
        if best >= threshold - close_call and best - second < close_call:
            return False
        targets[i] = _row_target(action, base, n, threshold)
    return True


def decode_clear_targets(
    action: np.ndarray, n_cutters: int, close_call: float
) -> np.ndarray | None:
    """:func:`decode_targets` of an action that is a near copy of another (the numpy actor's
    of torch's, equal to float32 rounding), or None where a row is a close call: its largest
    value within ``close_call`` of the threshold or of the row's second largest, or not a
    finite number. Where no row is, the near copy decodes as the original does. One compiled
    pass over the rows."""
    flat = np.ascontiguousarray(_float_action(action))
    if flat.shape[0] != n_cutters * n_cutters:
        raise ValueError(f"action: expected {n_cutters * n_cutters} values, got {flat.shape[0]}")
    targets = np.empty(n_cutters, dtype=np.intp)
    threshold = flat.dtype.type(ACT_THRESHOLD)
    if not _clear_targets_kernel(flat, threshold, float(close_call), targets):
        return None
    return targets


def warm_up_kernels() -> None:
    """Compile (or load from numba's cache) the kernels for every action precision now, so that
    the first stroke or request does not pay for it (about 3 s cold, 0.3 s cached)."""
    state = np.ones(2)
    for dtype in (np.float32, np.float64):
        decode_and_apply(np.zeros(4, dtype=dtype), state)
        decode_targets(np.zeros(4, dtype=dtype), 2)
        decode_clear_targets(np.zeros(4, dtype=dtype), 2, 1e-3)
    apply_targets_fast(state, np.full(2, LEAVE))


def apply_plan(state: np.ndarray, plan: Plan) -> PlanOutcome:
    """Carry out a plan on a state; outward moves change nothing but are reported as wrong."""
    state = np.asarray(state)
    if not plan.replace and not plan.moves:
        return PlanOutcome(np.array(state, dtype=np.float64))
    n = state.shape[0]
    for i in (*plan.replace, *(m.source for m in plan.moves), *(m.target for m in plan.moves)):
        if not 0 <= i < n:
            raise PlanError("plan", f"cutter index {i} is outside 0..{n - 1}")
    replace = plan.replace
    if not plan.moves and all(a < b for a, b in zip(replace, replace[1:], strict=False)):
        # Replacements alone (every rule's and candidate's plan): each renewed cutter at 1, as
        # the rows do it, without building the targets (this runs per plan per request).
        after = np.array(state, dtype=np.float64)
        after[list(replace)] = 1.0
        return PlanOutcome(after, list(replace))
    return apply_targets(state, plan.to_targets(n))
