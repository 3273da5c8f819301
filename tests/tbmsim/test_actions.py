import json

import numpy as np
import pytest

from tbmsim.actions import (
    ACT_THRESHOLD,
    LEAVE,
    Move,
    Plan,
    PlanError,
    apply_plan,
    apply_targets,
    apply_targets_fast,
    decode,
    decode_clear_targets,
    decode_targets,
    encode,
    moves_to_json,
    plan_from_json,
    plan_to_json,
)

N = 5


def sequential(state, targets):
    """The rows applied one by one, outermost cutter first, as docs/model.md (7.3) words it."""
    expected = np.asarray(state, dtype=np.float64).copy()
    for i in range(len(targets) - 1, -1, -1):
        j = targets[i]
        if j == i:
            expected[i] = 1.0
        elif 0 <= j < i:
            expected[j] = expected[i]
            expected[i] = 1.0
    return expected


def action(rows: dict[int, tuple[int, float]], n=N, fill=-1.0):
    a = np.full((n, n), fill, dtype=np.float32)
    for i, (j, value) in rows.items():
        a[i, j] = value
    return a.reshape(-1)


def test_threshold_at_point_nine():
    assert decode(action({2: (2, 0.8999)}), N).is_empty
    assert decode(action({2: (2, 0.9)}), N) == Plan(replace=(2,))


def test_argmax_decides_replace_move_and_wrong():
    a = action({4: (1, 0.95), 3: (3, 0.99), 1: (3, 1.0)})
    targets = decode_targets(a, N)
    assert targets.tolist() == [-1, 3, -1, 3, 1]
    plan = decode(a, N)
    assert plan.replace == (3,)
    assert Move(4, 1) in plan.moves
    assert Move(1, 3) in plan.moves  # outward: kept so it can be counted


def test_decode_never_fails_on_garbage():
    a = np.full(N * N, np.nan, dtype=np.float32)
    a[3] = 1.0  # row 0 holds NaN: its maximum is NaN, which never reaches the threshold
    a[N * 4 : N * 5] = [1.0, -1, -1, -1, -1]
    assert decode(a, N) == Plan(moves=(Move(4, 0),))
    assert decode(np.arange(N * N), N).moves[0] == Move(0, N - 1)  # integers are fine too
    decode(np.random.default_rng(0).normal(size=N * N) * 10, N)


def test_outward_move_changes_nothing_but_counts():
    state = np.array([0.1, 0.2, 0.3, 0.4, 0.5])
    out = apply_targets(state, decode_targets(action({1: (3, 1.0)}), N))
    np.testing.assert_array_equal(out.state, state)
    assert out.moved_wrong == [1]
    assert out.moved == [1]
    assert out.acted


def test_outermost_first_move_onto_cutter_that_is_itself_moved():
    # 4 -> 2 first (outermost first), then 2 -> 0 carries the life that 4 brought to 2.
    state = np.array([0.0, 0.6, 0.2, 0.7, 0.9])
    out = apply_plan(state, Plan.build(moves=[(4, 2), (2, 0)]))
    np.testing.assert_allclose(out.state, [0.9, 0.6, 1.0, 0.7, 1.0])
    assert out.moved_inward == [2, 4]


def test_move_onto_cutter_that_is_then_replaced():
    state = np.array([0.0, 0.6, 0.2, 0.7, 0.9])
    out = apply_plan(state, Plan.build(replace=[1], moves=[(3, 1)]))
    # 3 -> 1 first, then 1 is replaced: the moved cutter is thrown away.
    np.testing.assert_allclose(out.state, [0.0, 1.0, 0.2, 1.0, 0.9])
    assert out.replaced == [1] and out.moved_inward == [3]


def test_apply_does_not_mutate_input():
    state = np.zeros(N)
    apply_plan(state, Plan(replace=(0, 1)))
    assert not state.any()


def test_a_plan_of_replacements_alone_is_applied_as_its_rows_are():
    rng = np.random.default_rng(4)
    for _ in range(500):
        state = rng.random(N)
        state[rng.random(N) < 0.3] = 0.0
        replace = tuple(int(i) for i in np.flatnonzero(rng.random(N) < 0.4))
        # A cutter listed twice is taken as once, as its row takes it.
        for plan in (Plan(replace), Plan(replace + replace[:1])):
            out = apply_plan(state, plan)
            expected = apply_targets(state, plan.to_targets(N))
            np.testing.assert_array_equal(out.state, expected.state)
            assert out.state.dtype == np.float64 and out.state is not state
            assert (out.replaced, out.moved_inward, out.moved_wrong) == (
                expected.replaced, expected.moved_inward, expected.moved_wrong
            )


def test_encode_decode_round_trip():
    plan = Plan.build(replace=[0, 4], moves=[(3, 1), (2, 0)])
    vector = encode(plan, N)
    assert vector.shape == (N * N,) and vector.dtype == np.float32
    assert decode(vector, N) == plan


@pytest.mark.parametrize(
    ("plan", "field", "words"),
    [
        (Plan(replace=(5,)), "replace", "outside 0..4"),
        (Plan(replace=(-1,)), "replace", "outside"),
        (Plan.build(moves=[(7, 1)]), "move.from", "outside"),
        (Plan.build(moves=[(3, 9)]), "move.to", "outside"),
        (Plan.build(moves=[(1, 3)]), "move", "outward move"),
        (Plan.build(moves=[(2, 2)]), "move", "onto itself"),
        (Plan.build(replace=[3], moves=[(3, 1)]), "move", "both replaced and moved"),
        (Plan.build(moves=[(3, 1), (3, 0)]), "move", "more than once"),
    ],
)
def test_invalid_plans_refused_by_encode(plan, field, words):
    with pytest.raises(PlanError) as err:
        encode(plan, N)
    assert err.value.field == field
    assert words in err.value.rule


def test_plan_is_canonical():
    assert Plan.build(replace=[3, 1]) == Plan.build(replace=[1, 3])
    assert Plan().is_empty
    assert Plan.build(replace=[2], moves=[(4, 0)]).acted_on == (2, 4)


def test_apply_targets_matches_sequential_application_on_random_plans():
    rng = np.random.default_rng(0)
    n = 12
    for _ in range(2000):
        state = rng.uniform(0, 1, n)
        targets = np.where(rng.random(n) < 0.6, rng.integers(0, n, n), -1)
        out = apply_targets(state, targets)
        np.testing.assert_array_equal(out.state, sequential(state, targets))
        assert out.replaced == [i for i in range(n) if targets[i] == i]
        assert out.moved_inward == [i for i in range(n) if 0 <= targets[i] < i]
        assert out.moved_wrong == [i for i in range(n) if targets[i] > i]
        assert apply_targets_fast(state, targets)[5] == out.moved  # what step_plan rewards


@pytest.mark.parametrize("n", [1, 2, 3, 7, 8, 31, 32, 33, 41, 64])
def test_longest_chains_resolve(n):
    # Every cutter but the centre one moves one position inward: the life that ends up at 0
    # comes from n - 1, carried along the whole chain.
    state = np.linspace(0.1, 0.9, n)
    targets = np.arange(n) - 1
    after = apply_targets(state, targets).state
    np.testing.assert_array_equal(after, sequential(state, targets))
    assert after[0] == state[-1]


def test_fused_decode_and_apply_matches_the_two_steps():
    from tbmsim.actions import decode_and_apply

    rng = np.random.default_rng(3)
    for n in (1, 2, 5, 41):
        for trial in range(300):
            state = rng.uniform(0, 1, n)
            kind = trial % 4
            if kind == 0:  # uniform in [-1, 1]: most rows act
                a = rng.uniform(-1, 1, n * n).astype(np.float32)
            elif kind == 1:  # saturated outputs: ties on 1.0 go to the first one
                a = np.clip(rng.normal(0, 2, n * n), -1, 1).astype(np.float32)
            elif kind == 2:  # NaN here and there, in float64
                a = rng.uniform(-1, 1, n * n)
                a[rng.random(n * n) < 0.1] = np.nan
            else:  # integers
                a = rng.integers(-1, 2, n * n)
            targets = decode_targets(a, n)
            two_steps = apply_targets(state, targets)
            after, replaced, inward, destinations, wrong, moved = decode_and_apply(a, state)
            np.testing.assert_array_equal(after, two_steps.state)
            np.testing.assert_array_equal(after, sequential(state, targets))
            assert replaced == two_steps.replaced
            assert inward == two_steps.moved_inward
            assert destinations == targets[inward].tolist()
            assert wrong == two_steps.moved_wrong
            assert moved == two_steps.moved


def test_fused_decode_reads_any_layout_and_refuses_a_wrong_length():
    from tbmsim.actions import decode_and_apply

    rng = np.random.default_rng(4)
    n = 6
    state = rng.uniform(0, 1, n)
    wide = rng.uniform(-1, 1, (n * n, 2)).astype(np.float32)
    strided = wide[:, 0]  # a column view: not contiguous
    assert not strided.flags.c_contiguous
    after = decode_and_apply(strided, state)[0]
    np.testing.assert_array_equal(after, sequential(state, decode_targets(strided, n)))
    np.testing.assert_array_equal(
        decode_and_apply(strided.reshape(n, n), state)[0], after
    )  # a 2-D (n, n) action is read row by row like the flat one
    half = strided.astype(np.float16)  # neither float32 nor float64: read as float64
    np.testing.assert_array_equal(
        decode_and_apply(half, state)[0], sequential(state, decode_targets(half, n))
    )
    with pytest.raises(ValueError, match="action: expected 36 values"):
        decode_and_apply(np.zeros(35, dtype=np.float32), state)


def test_the_plan_json_codec_round_trips_and_names_what_is_wrong():
    plan = Plan.build([4, 1], [(9, 2), (7, 3)])
    data = plan_to_json(plan)
    assert data == {"replace": [1, 4], "move": [{"from": 7, "to": 3}, {"from": 9, "to": 2}]}
    assert plan_from_json(data) == plan
    assert plan_from_json(json.loads(json.dumps(data))) == plan
    assert plan_from_json({}) == Plan()
    assert moves_to_json(plan.moves) == data["move"]
    bad = [
        ({"replace": 3}, "plan: replace and move must be lists"),
        ({"move": [{"from": 1}]}, 'plan.move: each move must be {"from": i, "to": j}'),
        ({"move": [[3, 1]]}, 'plan.move: each move must be {"from": i, "to": j}'),
        ({"replace": [True]}, "plan: cutter index True is not an integer"),
        ({"replace": [1.0]}, "plan: cutter index 1.0 is not an integer"),
        ({"move": [{"from": "4", "to": 1}]}, "plan: cutter index '4' is not an integer"),
    ]
    for data, message in bad:
        with pytest.raises(PlanError) as err:
            plan_from_json(data)
        assert str(err.value) == message
    with pytest.raises(PlanError, match="^performed: replace and move"):
        plan_from_json({"replace": None}, "performed")


def _close_rows_spelled_out(action: np.ndarray, n: int, close_call: float) -> bool:
    """Whether any row is a close call, row by row as decode_clear_targets words it."""
    for row in np.asarray(action, dtype=np.float64).reshape(n, n):
        if np.isnan(row).any() or not np.isfinite(row.max()):
            return True
        ordered = np.sort(row)
        best = ordered[-1]
        second = ordered[-2] if n > 1 else -np.inf
        if abs(best - ACT_THRESHOLD) < close_call:
            return True
        if best >= ACT_THRESHOLD - close_call and best - second < close_call:
            return True
    return False


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_clear_targets_are_decode_targets_unless_a_row_is_a_close_call(dtype):
    rng = np.random.default_rng(3)
    n, close_call = 6, 0.02
    cleared = 0
    for _ in range(3000):
        action = rng.uniform(0.7, 1.0, n * n).astype(dtype)
        targets = decode_clear_targets(action, n, close_call)
        assert (targets is None) == _close_rows_spelled_out(action, n, close_call)
        if targets is not None:
            cleared += 1
            np.testing.assert_array_equal(targets, decode_targets(action, n))
    assert 100 < cleared < 2900  # both outcomes are exercised


@pytest.mark.parametrize(
    "row, clear",
    [
        ([0.95, 0.95, 0.1], False),  # a tie at the top
        ([0.95, 0.9495, 0.1], False),  # best and second within the close call
        ([0.95, 0.9, 0.1], True),  # the second at the threshold does not matter
        ([0.9004, 0.1, 0.1], False),  # the best at the threshold
        ([0.5, 0.5, 0.1], True),  # a tie far below the threshold leaves the cutter alone
        ([np.nan, 0.1, 0.1], False),
        ([np.inf, 0.1, 0.1], False),
        ([-np.inf, 0.95, 0.1], True),
    ],
)
def test_close_calls_of_one_row(row, clear):
    action = np.full(9, 0.1)
    action[:3] = row
    targets = decode_clear_targets(action, 3, 1e-3)
    assert (targets is not None) == clear
    if clear:
        np.testing.assert_array_equal(targets, decode_targets(action, 3))


def test_one_cutter_has_no_second_value_to_tie_with():
    np.testing.assert_array_equal(decode_clear_targets(np.array([0.95]), 1, 1e-3), [0])
    np.testing.assert_array_equal(decode_clear_targets(np.array([0.2]), 1, 1e-3), [LEAVE])
    assert decode_clear_targets(np.array([0.9]), 1, 1e-3) is None
