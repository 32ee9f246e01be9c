"""The breakthrough hold: the rule on hand-made passes, the block stepped in a simulator,
z_planner's hold, and where the controller puts it."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydrake.math import RigidTransform
from pydrake.systems.analysis import Simulator

from craniodrill.diagrams.scenario import breakthrough_ratio_for, load_scenario
from craniodrill.systems.breakthrough import (
    Breakthrough,
    BreakthroughMemory,
    BreakthroughRule,
    fill_gaps,
)
from craniodrill.systems.z_planner import ZPlanner, hold_points

N = 8
RULE = BreakthroughRule(ratio=0.5, min_descent=4e-6, min_completion=0.7,
                        reference_force=0.05, period_s=16.0)


def passes(memory: BreakthroughMemory, point: int, rows) -> list[bool]:
    """Feeds (time, height, |F_z|, completion) passes of one point; what each returned."""
    made = []
    for time_s, height, force, completion in rows:
        z = np.zeros(N)
        z[point] = height
        c = np.zeros(N)
        c[point] = completion
        made.append(memory.observe(time_s, point, -force, z, c))
    return made


def test_a_fall_in_thrust_per_descent_makes_a_point_through():
    memory = BreakthroughMemory(N, RULE)
    # Passes 16 s apart, 20 um lower each time at 0.2 N: 1e4 N/m. Then 10 um at 0.02 N:
    # 2e3 N/m, a fifth of the peak.
    made = passes(memory, 3, [(0.0, 0.0, 0.0, 0.0), (16.0, -20e-6, 0.2, 0.5),
                              (32.0, -40e-6, 0.2, 0.75), (48.0, -50e-6, 0.02, 0.9)])
    assert made == [False, False, False, True]
    assert memory.peak[3] == pytest.approx(1e4)
    np.testing.assert_array_equal(np.flatnonzero(memory.through), [3])
    # Through stays through; a second report of the same point is not "made" again.
    assert passes(memory, 3, [(64.0, -60e-6, 0.02, 0.95)]) == [False]
    assert memory.through[3] == 1.0


def test_a_weak_pass_a_low_estimate_or_no_descent_say_nothing():
    # The estimate below min_completion: not through, however low the force.
    low_c = BreakthroughMemory(N, RULE)
    assert passes(low_c, 1, [(0.0, 0.0, 0.0, 0.0), (16.0, -20e-6, 0.2, 0.5),
                             (32.0, -30e-6, 0.01, 0.6)]) == [False] * 3
    # 3 um of descent is below min_descent: no chip, so the thrust says nothing.
    no_descent = BreakthroughMemory(N, RULE)
    assert passes(no_descent, 1, [(0.0, 0.0, 0.0, 0.0), (16.0, -20e-6, 0.2, 0.5),
                                  (32.0, -23e-6, 0.0, 0.9)]) == [False] * 3
    # Passes under reference_force never set a peak (the burr in the air or grazing).
    weak = BreakthroughMemory(N, RULE)
    assert passes(weak, 1, [(0.0, 0.0, 0.0, 0.0), (16.0, -20e-6, 0.04, 0.5),
                            (32.0, -40e-6, 0.001, 0.9)]) == [False] * 3
    assert weak.peak[1] == 0.0


def test_ticks_of_one_pass_and_a_skipped_pass_do_not_count_as_passes():
    memory = BreakthroughMemory(N, RULE)
    passes(memory, 2, [(0.0, 0.0, 0.0, 0.0), (16.0, -20e-6, 0.2, 0.5)])
    # A second tick of the same visit (0.05 s later) is ignored, whatever it reads.
    assert passes(memory, 2, [(16.05, -21e-6, 0.0, 0.9)]) == [False]
    assert memory.last_time[2] == 16.0
    # Two turns later (a pass skipped): the descent spans two passes, so only re-baseline.
    assert passes(memory, 2, [(48.0, -60e-6, 0.05, 0.9)]) == [False]
    assert memory.last_time[2] == 48.0 and memory.last_z[2] == pytest.approx(-60e-6)
    # The memory round-trips through the block's state vector.
    again = BreakthroughMemory.from_vector(memory.to_vector(), RULE)
    for name in ("last_time", "last_z", "peak", "through"):
        np.testing.assert_array_equal(getattr(again, name), getattr(memory, name))


def test_gaps_of_up_to_fill_gap_points_between_through_points_are_held():
    flags = np.array([1, 0, 0, 1, 0, 0, 0, 0, 1, 0], dtype=float)
    # Gaps: 2 (points 1-2), 4 (4-7), and 1 round the end (point 9, between 8 and 0).
    np.testing.assert_array_equal(fill_gaps(flags, 3), [1, 1, 1, 1, 0, 0, 0, 0, 1, 1])
    np.testing.assert_array_equal(fill_gaps(flags, 4), np.ones(10))
    np.testing.assert_array_equal(fill_gaps(flags, 0), flags)
    np.testing.assert_array_equal(fill_gaps(np.zeros(5), 3), np.zeros(5))
    # A single through point: its gap is the rest of the circle.
    np.testing.assert_array_equal(fill_gaps(np.eye(6)[2], 3), np.eye(6)[2])
    np.testing.assert_array_equal(fill_gaps(np.eye(4)[2], 3), np.ones(4))


@settings(max_examples=80, deadline=None)
@given(st.lists(st.sampled_from([0.0, 1.0]), min_size=1, max_size=40), st.integers(0, 6))
def test_filling_gaps_only_adds_and_is_idempotent(flags, gap):
    flags = np.asarray(flags)
    filled = fill_gaps(flags, gap)
    assert np.all(filled >= flags)
    np.testing.assert_array_equal(fill_gaps(filled, gap), filled)
    # A point added lies within gap points of a flagged point on both sides.
    n = len(flags)
    for i in np.flatnonzero(filled > flags):
        before = [flags[(i - d) % n] for d in range(1, gap + 1)]
        after = [flags[(i + d) % n] for d in range(1, gap + 1)]
        assert max(before) == 1.0 and max(after) == 1.0


def test_bad_thresholds_name_their_key():
    with pytest.raises(ValueError, match="planner.breakthrough_ratio"):
        BreakthroughRule(ratio=1.2)
    with pytest.raises(ValueError, match="planner.breakthrough_min_descent"):
        BreakthroughRule(min_descent=0.0)
    with pytest.raises(ValueError, match="planner.breakthrough_fill_gap"):
        BreakthroughRule(fill_gap=-1)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(0, N - 1), st.floats(0.0, 40e-6),
                          st.floats(0.0, 0.5), st.floats(0.0, 1.0)),
                min_size=1, max_size=60))
def test_through_only_grows_and_only_where_the_estimate_allows(visits):
    memory = BreakthroughMemory(N, RULE)
    heights = np.zeros(N)
    before = memory.through.copy()
    for k, (point, descent, force, completion) in enumerate(visits):
        heights[point] -= descent
        c = np.full(N, completion)
        made = memory.observe(16.0 * (k + 1), point, force, heights, c)
        assert np.all(memory.through >= before)  # never reset
        if made:
            assert completion >= RULE.min_completion and descent > RULE.min_descent
        before = memory.through.copy()


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-1e-3, 1e-3), min_size=N, max_size=N),
       st.lists(st.floats(-1e-3, 1e-3), min_size=N, max_size=N),
       st.lists(st.sampled_from([0.0, 1.0]), min_size=N, max_size=N))
def test_held_points_are_never_lowered(z, z_new, hold):
    z, z_new, hold = map(np.asarray, (z, z_new, hold))
    held = hold_points(z, z_new, hold)
    assert np.all(held[hold == 1.0] >= z[hold == 1.0])
    np.testing.assert_array_equal(held[hold == 0.0], z_new[hold == 0.0])
    np.testing.assert_array_equal(held, np.where(hold == 1.0, np.maximum(z, z_new), z_new))


def test_the_block_stepped_flags_the_point_and_z_planner_holds_it():
    """Breakthrough stepped in a simulator over three passes of point 0, then a ZPlanner
    given its output holds that point while its neighbour (same c) descends."""
    center = np.zeros(2)
    block = Breakthrough(N, center, rate_hz=10.0, rule=RULE)
    simulator = Simulator(block)
    context = simulator.get_mutable_context()
    # Point 0 sits at -180 deg (fusion.drill_index_of): the tip at (-r, 0).
    block.GetInputPort("tip_pose").FixValue(context, RigidTransform([-4e-3, 0.0, 0.0]))
    block.GetInputPort("c").FixValue(context, np.full(N, 0.9))
    z = np.zeros(N)
    for turn, (descent, force) in enumerate([(0.0, 0.0), (20e-6, 0.2), (20e-6, 0.2),
                                             (10e-6, 0.01)]):
        z[0] -= descent
        block.GetInputPort("z_points").FixValue(context, z)
        block.GetInputPort("force").FixValue(context, [0.0, 0.0, -force])
        simulator.AdvanceTo(16.0 * turn + 0.15)  # a tick (0.1 s period) inside the visit
        through = block.GetOutputPort("through").Eval(context)
        assert through[0] == (1.0 if turn == 3 else 0.0)
        # Then the drill is away from point 0 until the next pass.
        block.GetInputPort("tip_pose").FixValue(context, RigidTransform([4e-3, 0.0, 0.0]))
        simulator.AdvanceTo(16.0 * turn + 8.0)
        block.GetInputPort("tip_pose").FixValue(context, RigidTransform([-4e-3, 0.0, 0.0]))
    np.testing.assert_array_equal(block.GetOutputPort("through").Eval(context),
                                  np.eye(N)[0])

    planner = ZPlanner(N, v_z=-6e-6, rate_hz=10.0, z_initial=0.0, with_hold=True)
    planner_simulator = Simulator(planner)
    planner_context = planner_simulator.get_mutable_context()
    planner.GetInputPort("c").FixValue(planner_context, np.full(N, 0.5))
    planner.GetInputPort("o_z").FixValue(planner_context, np.zeros(N))
    planner.GetInputPort("hold").FixValue(planner_context, np.eye(N)[0])
    planner_simulator.AdvanceTo(1.0)
    heights = planner.GetOutputPort("z_points").Eval(planner_context)
    assert heights[0] == 0.0
    # The others: 10 updates (t = 0, 0.1, ..., 0.9) at (1 - 0.5) x 6 um/s x 0.1 s, or 11
    # if Drake ran the update at t = 1.0 too.
    assert heights[1] < -2.9e-6 and heights[1] == pytest.approx(heights[2])


def test_the_hold_is_on_for_fused_eggs_only_unless_set():
    def ratio(*overrides: str) -> float:
        return breakthrough_ratio_for(load_scenario(overrides=list(overrides)))

    assert ratio() == 0.5  # the default scenario: egg, image_force
    assert ratio("perception.mode=image") == 0.0
    assert ratio("perception.mode=oracle") == 0.0
    assert ratio("specimen.kind=mouse") == 0.0
    assert ratio("specimen.kind=mouse", "planner.breakthrough_ratio=0.4") == 0.4
    assert ratio("perception.mode=oracle", "planner.breakthrough_ratio=0.3") == 0.3
