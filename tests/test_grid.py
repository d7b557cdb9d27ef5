import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flexflip_cli.errors import GridError
from flexflip_cli.grid import ORDERS, AxisRange, GridSpec, plan_order


def test_paper_grid_is_table_one():
    g = GridSpec.paper()
    assert list(g.x.values()) == [30, 40, 50, 60, 70, 80, 90]
    assert len(g.z.values()) == 20 and g.z.values()[-1] == 135
    assert len(g.theta.values()) == 13
    assert g.n_trials == 9100


@pytest.mark.parametrize("text", ["1:0:1", "0:1:0", "0:1:-1", "a:b:c", "1:2", "0:nan:1"])
def test_bad_ranges_are_grid_errors(text):
    with pytest.raises(GridError):
        AxisRange.parse(text, "x")


axes = st.tuples(
    st.integers(-50, 150), st.integers(0, 6), st.sampled_from([0.5, 1.0, 2.0, 10.0])
).map(lambda t: AxisRange(float(t[0]), float(t[0] + t[1] * t[2]), t[2]))


@settings(max_examples=60, deadline=None)
@given(axes, axes, axes, st.integers(1, 4), st.sampled_from(ORDERS), st.integers(0, 2**32 - 1))
def test_plan_is_a_permutation_of_the_grid(x, z, theta, repeats, order, seed):
    grid = GridSpec(x, z, theta, repeats)
    plan = plan_order(grid, order, seed)
    assert len(plan) == grid.n_trials
    assert [t.trial_index for t in plan] == list(range(len(plan)))
    pairs = {(t.config_index, t.repeat) for t in plan}
    assert len(pairs) == grid.n_trials
    configs = grid.configs()
    for t in plan:
        assert (t.x_mm, t.z_mm, t.theta_deg) == tuple(configs[t.config_index])
        assert x.start <= t.x_mm <= x.stop and z.start <= t.z_mm <= z.stop and theta.start <= t.theta_deg <= theta.stop


@settings(max_examples=30, deadline=None)
@given(axes, axes, axes, st.integers(1, 3))
def test_serpentine_moves_one_grid_step_at_a_time(x, z, theta, repeats):
    grid = GridSpec(x, z, theta, repeats)
    plan = plan_order(grid, "serpentine")
    steps = {"x": x.step, "z": z.step, "theta": theta.step}
    for a, b in zip(plan, plan[1:]):
        moved = [
            abs(b.x_mm - a.x_mm) / steps["x"], abs(b.z_mm - a.z_mm) / steps["z"],
            abs(b.theta_deg - a.theta_deg) / steps["theta"],
        ]  # fmt: skip
        assert sum(m > 1e-9 for m in moved) <= 1 and max(moved) <= 1 + 1e-9


def test_serpentine_travels_less_than_random():
    grid = GridSpec.paper()
    def travel(plan):
        p = np.array([(t.x_mm, t.z_mm, t.theta_deg) for t in plan])
        return np.abs(np.diff(p, axis=0)).sum()
    assert travel(plan_order(grid, "serpentine")) < 0.05 * travel(plan_order(grid, "random", 1))


def test_blocked_runs_repeats_back_to_back_and_random_is_seeded():
    grid = GridSpec(AxisRange(0, 2, 1), AxisRange(0, 2, 1), AxisRange(0, 1, 1), 4)
    plan = plan_order(grid, "blocked", 3)
    for i in range(0, len(plan), 4):
        assert len({t.config_index for t in plan[i : i + 4]}) == 1
    assert plan_order(grid, "random", 5) == plan_order(grid, "random", 5)
    assert plan_order(grid, "random", 5) != plan_order(grid, "random", 6)


def test_grid_file(tmp_path):
    f = tmp_path / "g.toml"
    f.write_text('x = [50, 70, 10]\nz = "120:125:1"\nrepeats = 2\n')
    g = GridSpec.from_toml(f)
    assert list(g.x.values()) == [50, 60, 70] and g.theta == GridSpec.paper().theta and g.n_trials == 3 * 6 * 13 * 2
    f.write_text("x = [50, 70, 10]\ncolour = 1\n")
    with pytest.raises(GridError, match="colour"):
        GridSpec.from_toml(f)
    f.write_text("x = [50, 70\n")
    with pytest.raises(GridError, match="malformed"):
        GridSpec.from_toml(f)


@pytest.mark.parametrize(("text", "values"), [("0:12:5", "0, 5, 10"), ("116:135:2", "116, 118, 120, …, 134")])
def test_a_stop_the_step_does_not_reach_is_refused(text, values):
    with pytest.raises(GridError, match=f"STOP .* is not reached .*{values}"):
        AxisRange.parse(text, "theta")


def test_ranges_that_reach_their_stop_are_kept_inclusive():
    assert list(AxisRange.parse("0:10:5", "theta").values()) == [0, 5, 10]
    assert list(AxisRange.parse("0.1:0.3:0.1", "z").values()) == pytest.approx([0.1, 0.2, 0.3])


def test_a_grid_file_whose_stop_is_off_the_step_is_refused_but_a_stored_grid_still_loads(tmp_path):
    grid = tmp_path / "g.toml"
    grid.write_text("x = [50, 70, 10]\ntheta = [0, 12, 5]\n")
    with pytest.raises(GridError, match="theta: STOP 12 is not reached"):
        GridSpec.from_toml(grid)
    # A run made before the check keeps resuming: its manifest's grid is read as it was.
    assert list(GridSpec.from_mapping({"theta": [0, 12, 5]}).theta.values()) == [0, 5, 10]


def test_plan_with_an_unreached_stop_exits_2_in_one_line():
    from helpers import invoke

    r = invoke("plan", "--theta", "0:12:5")
    assert r.exit_code == 2 and r.stdout == "" and r.stderr.count("\n") == 1
    assert "--theta 0:12:5: STOP 12 is not reached by steps of 5 from 0" in r.stderr and "give STOP 10 or 15" in r.stderr
