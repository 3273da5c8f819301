"""The action codec of the paper (SPEC.md "Actions") and the one function that applies a plan.

A cutter's *target* says what happens to it: ``-1`` leave it, ``i`` (its own index) replace it,
``j < i`` move it to ``j`` (the cutter at ``j`` is taken out, ``i`` gets a new cutter), ``j > i`` an
invalid outward move (no change, counted and penalised as a moved cutter). The flat ``n*n``
vector encodes one row of ``n`` values per cutter: a row whose maximum is below 0.9 leaves the
cutter alone, otherwise its argmax is the target. Rows are applied from the outermost cutter
inwards, each on the state as already changed.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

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
    "decode_targets",
    "encode",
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
        replace = [int(i) for i in acted if targets[i] == i]
        moves = [Move(int(i), int(targets[i])) for i in acted if targets[i] != i]
        return cls(tuple(replace), tuple(moves))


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
    """Per-cutter targets from the flat ``n*n`` action vector; never fails."""
    targets, reaches = _row_argmax(action, n_cutters)
    targets[~reaches] = LEAVE
    return targets


def _row_argmax(action: np.ndarray, n_cutters: int) -> tuple[np.ndarray, np.ndarray]:
    """Each row's argmax and whether its value reaches the threshold (SPEC.md "Actions")."""
    flat = np.asarray(action)
    if flat.dtype.kind != "f":
        flat = flat.astype(np.float64)
    flat = flat.reshape(-1)
    targets = flat.reshape(n_cutters, n_cutters).argmax(axis=1)
    # A row holding NaN has its argmax on the NaN, which never reaches the threshold: a
    # malformed agent output leaves the cutter alone. Compared in the action's own precision, so
    # a float32 0.9 counts as reaching 0.9.
    reaches = flat[targets + _row_starts(n_cutters)] >= flat.dtype.type(ACT_THRESHOLD)
    return targets, reaches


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


def apply_targets(state: np.ndarray, targets: np.ndarray) -> PlanOutcome:
    """Apply per-cutter targets from the outermost cutter inwards to a copy of ``state``.

    Applying the rows one by one from the outside in is equivalent to this closed form: a
    position's final life is 1 if it was replaced or moved away; otherwise it holds what the last
    mover onto it brought, i.e. the mover with the smallest index among those targeting it (rows
    run outside-in), and what a mover brings is, recursively, its own position's value. Following
    those "who wrote me" pointers to a position nobody wrote gives the life that ends up there;
    pointer jumping resolves every chain in log2(n) numpy steps instead of a loop over rows.
    """
    new_state, replaced, sources, _, wrong = apply_targets_fast(
        np.asarray(state, dtype=np.float64), targets
    )
    return PlanOutcome(new_state, replaced, sources, wrong)


def apply_targets_fast(
    original: np.ndarray, targets: np.ndarray
) -> tuple[np.ndarray, list[int], list[int], list[int], list[int]]:
    """:func:`apply_targets` without the result object: ``(state after, replaced, inward-moved
    sources, their targets, wrongly moved sources)``."""
    targets = np.asarray(targets, dtype=np.intp)
    # ndarray.nonzero() rather than np.flatnonzero: the wrapper costs more than the work here.
    acted = (targets != LEAVE).nonzero()[0]
    return _apply_acted(original, acted, targets[acted])


def decode_and_apply(
    action: np.ndarray, state: np.ndarray
) -> tuple[np.ndarray, list[int], list[int], list[int], list[int]]:
    """``apply_targets_fast(state, decode_targets(action, n))`` in one pass, for the
    environment's step: the decoding's intermediate arrays feed the application directly."""
    targets, reaches = _row_argmax(action, state.shape[0])
    acted = reaches.nonzero()[0]
    return _apply_acted(state, acted, targets[acted])


def _apply_acted(
    original: np.ndarray, acted: np.ndarray, acted_targets: np.ndarray
) -> tuple[np.ndarray, list[int], list[int], list[int], list[int]]:
    """The closed form of :func:`apply_targets` for the acted-on cutters ``acted`` (ascending)
    and their targets."""
    if not acted.size:
        return original.copy(), [], [], [], []
    n = original.shape[0]
    inward = acted_targets < acted
    sources = acted[inward]
    replaced = acted[acted_targets == acted]
    wrong = acted[acted_targets > acted].tolist()
    if sources.size:
        destinations = acted_targets[inward]
        # pointer[j] < n: the cutter that last wrote position j; an unwritten position j points
        # at j + n, and entries n.. point at themselves. Following a chain ends on the unwritten
        # position k whose life ends up at j, or one hop further on k + n: taken modulo n both
        # are k, so no np.where is needed to tell them apart.
        pointer = _unwritten_pointers(n).copy()
        np.minimum.at(pointer, destinations, sources)
        # Each hop of a chain is a different mover, so reaching k takes at most len(sources)
        # hops: bit_length(len(sources) - 1) doublings cover that; further ones change nothing.
        for _ in range((sources.size - 1).bit_length()):
            pointer = pointer[pointer]
        new_state = original.take(pointer[:n], mode="wrap")
        new_state[sources] = 1.0
        sources_list = sources.tolist()
        destinations_list = destinations.tolist()
    else:
        new_state = original.copy()
        sources_list = destinations_list = []
    new_state[replaced] = 1.0
    return new_state, replaced.tolist(), sources_list, destinations_list, wrong


@functools.cache
def _unwritten_pointers(n: int) -> np.ndarray:
    pointers = np.concatenate([np.arange(n), np.arange(n)]) + n
    pointers.flags.writeable = False
    return pointers


@functools.cache
def _row_starts(n: int) -> np.ndarray:
    starts = np.arange(n) * n
    starts.flags.writeable = False
    return starts


def apply_plan(state: np.ndarray, plan: Plan) -> PlanOutcome:
    """Carry out a plan on a state; outward moves change nothing but are reported as wrong."""
    state = np.asarray(state)
    n = state.shape[0]
    for i in (*plan.replace, *(m.source for m in plan.moves), *(m.target for m in plan.moves)):
        if not 0 <= i < n:
            raise PlanError("plan", f"cutter index {i} is outside 0..{n - 1}")
    return apply_targets(state, plan.to_targets(n))
