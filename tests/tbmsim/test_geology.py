import numpy as np
import pytest

from tbmsim.config import SiteConfig
from tbmsim.geology import (
    GeologyLogError,
    blocky_failure_chance,
    bounded_random_walk,
    fpi_blocky,
    generate_geology,
    load_geology_log,
    penetration_rate,
    thrust_force,
)

C = SiteConfig()


def test_walk_stays_in_bounds_and_steps_are_small():
    walk = bounded_random_walk(np.random.default_rng(1), 20_000)
    assert walk.min() >= 0 and walk.max() <= 1
    assert np.abs(np.diff(walk)).max() <= 0.05


def test_walk_reverses_a_step_that_would_leave():
    class Rigged:
        def uniform(self, low, high, size=None):
            return 0.99 if size is None else np.array([0.04, -0.02])

    np.testing.assert_allclose(bounded_random_walk(Rigged(), 2), [0.95, 0.93])


def test_penetration_model_hand_values():
    jv, ucs = np.array([10.0]), np.array([100.0])
    fpi = fpi_blocky(jv, ucs)
    assert fpi[0] == pytest.approx(np.e**6 * 10**-0.82 * 100**0.17)
    tf = thrust_force(jv, 8.0)
    assert tf[0] == pytest.approx(8 * (-523 * np.log(10) + 2312))
    assert penetration_rate(tf, fpi, 8.0)[0] == pytest.approx(tf[0] / (8 * fpi[0]))


def test_thrust_is_capped_and_zero_jv_stays_finite():
    assert thrust_force(np.array([1e-5]), 8.0)[0] == 20_000
    assert np.isfinite(fpi_blocky(np.array([0.0]), np.array([80.0]))).all()
    assert np.isfinite(thrust_force(np.array([0.0]), 8.0)).all()


def test_blocky_chance_table():
    fpi = np.array([350, 300, 250, 200.5, 200, 150, 100.5, 100, 75, 50, 49.9, 10])
    expected = [
        0,
        1 / 100,
        1 / 100,
        1 / 100,
        1 / 50,
        1 / 50,
        1 / 50,
        1 / 10,
        1 / 10,
        1 / 10,
        1 / 100,
        1 / 100,
    ]
    np.testing.assert_allclose(blocky_failure_chance(fpi), expected)


def test_generate_is_seeded_and_blocky_events_are_one_to_three_distinct_cutters():
    a = generate_geology(C, np.random.default_rng(5))
    b = generate_geology(C, np.random.default_rng(5))
    np.testing.assert_array_equal(a.penetration, b.penetration)
    assert len(a) == 1000
    assert a.jv.min() >= 0 and a.jv.max() <= 22
    assert a.ucs.min() >= 80 and a.ucs.max() <= 110
    events = [e for e in a.blocky_broken if len(e)]
    assert events
    for e in events:
        assert 1 <= len(e) <= 3 and len(set(e.tolist())) == len(e)


def test_blocky_event_rate_matches_table_one():
    rng = np.random.default_rng(0)
    expected = got = 0.0
    for _ in range(50):
        g = generate_geology(C, rng)
        expected += blocky_failure_chance(g.fpi).sum()
        got += g.blocky_events
    assert abs(got - expected) < 4 * np.sqrt(expected)


def write(tmp_path, text):
    path = tmp_path / "log.csv"
    path.write_text(text)
    return path


def test_log_with_jv_ucs(tmp_path):
    cfg = SiteConfig(strokes_per_episode=3)
    path = write(tmp_path, "jv,ucs\n10,100\n5,90\n2,85\n99,99\n")
    g = load_geology_log(path, cfg, np.random.default_rng(0))
    np.testing.assert_allclose(g.jv, [10, 5, 2])
    assert g.penetration[0] == pytest.approx(
        penetration_rate(
            thrust_force(np.array([10.0]), 8), fpi_blocky(np.array([10.0]), np.array([100.0])), 8
        )[0]
    )


def test_log_with_penetration_and_given_breaks(tmp_path):
    cfg = SiteConfig(strokes_per_episode=2)
    path = write(tmp_path, "penetration,blocky_broken\n4.5,\n3.0,3;7\n")
    g = load_geology_log(path, cfg, np.random.default_rng(0))
    np.testing.assert_allclose(g.penetration, [4.5, 3.0])
    assert g.blocky_broken[1].tolist() == [3, 7]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "line 1"),
        ("depth,rock\n1,2\n", "line 1: the header must name"),
        ("jv,ucs\n10,100\n5,abc\n", "line 3, column 'ucs': 'abc' is not a number"),
        ("jv,ucs\n10,100\n-5,90\n", "line 3, column 'jv'"),
        ("penetration\n0\n1\n", "line 2, column 'penetration'"),
        ("jv,ucs\n10,100\n", "line 3: the log holds 1 strokes"),
        ("jv,ucs\n10,100\n5\n", "line 3: expected 2 columns"),
        ("penetration,blocky_broken\n3,1\n3,77\n", "line 3, column 'blocky_broken'"),
    ],
)
def test_malformed_logs_name_line_and_column(tmp_path, text, message):
    cfg = SiteConfig(strokes_per_episode=2)
    with pytest.raises(GeologyLogError, match=message):
        load_geology_log(write(tmp_path, text), cfg, np.random.default_rng(0))


def test_blocky_rate_scale_multiplies_table_one_and_keeps_it_at_one():
    """A calibrated site's ``blocky_rate_scale`` (trainer calibrate): 1 draws exactly the
    table's events, 3 three times as many (chances capped at 1), 0 none."""
    from tbmsim.geology import blocky_chance

    fpi = np.array([400.0, 250.0, 150.0, 75.0, 20.0])
    np.testing.assert_array_equal(blocky_chance(fpi, 1.0), blocky_failure_chance(fpi))
    np.testing.assert_allclose(blocky_chance(fpi, 20.0), [0.0, 0.2, 0.4, 1.0, 0.2])
    base = SiteConfig()
    same = generate_geology(base.with_overrides(blocky_rate_scale=1.0), np.random.default_rng(3))
    plain = generate_geology(base, np.random.default_rng(3))
    assert [b.tolist() for b in same.blocky_broken] == [b.tolist() for b in plain.blocky_broken]
    events = {
        scale: sum(
            generate_geology(base.with_overrides(blocky_rate_scale=scale),
                             np.random.default_rng(seed)).blocky_events
            for seed in range(20)
        )
        for scale in (0.0, 1.0, 3.0)
    }
    assert events[0.0] == 0
    assert 2.5 < events[3.0] / events[1.0] < 3.5
