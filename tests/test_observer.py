"""The outcome observer: latches an intervention after significant membrane damage."""

import math

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import TrajectorySource
from pydrake.trajectories import PiecewisePolynomial

from craniodrill.systems.observer import Observer, ObserverConfig, observer_step

CONFIG = ObserverConfig(significant_damage_depth=60e-6, reaction_delay=1.0, rate_hz=30.0)
NOTHING = np.array([0.0, np.nan, np.nan])


def test_below_the_threshold_nothing_happens():
    state = observer_step(NOTHING, 59.9e-6, 3.0, CONFIG)
    assert state[0] == 0.0 and math.isnan(state[1]) and math.isnan(state[2])


def test_seen_then_stopped_after_the_delay():
    seen = observer_step(NOTHING, 60e-6, 2.0, CONFIG)
    assert seen[0] == 0.0 and seen[1] == 2.0 and math.isnan(seen[2])
    waiting = observer_step(seen, 80e-6, 2.9, CONFIG)
    assert waiting[0] == 0.0 and waiting[1] == 2.0
    stopped = observer_step(waiting, 80e-6, 3.0, CONFIG)
    assert stopped[0] == 1.0 and stopped[2] == 3.0


def test_damage_once_seen_is_not_forgotten_and_the_latch_holds():
    seen = observer_step(NOTHING, 70e-6, 1.0, CONFIG)
    dropped = observer_step(seen, 0.0, 1.5, CONFIG)  # the input fell again
    stopped = observer_step(dropped, 0.0, 2.0, CONFIG)
    assert stopped[0] == 1.0 and stopped[2] == 2.0
    later = observer_step(stopped, 0.0, 9.0, CONFIG)
    np.testing.assert_array_equal(later, stopped)


def _run_ramp(until: float, slope: float = 10e-6):
    """membrane_depth(t) = slope t (m) into the observer; simulate to ``until`` s."""
    builder = DiagramBuilder()
    ramp = PiecewisePolynomial.FirstOrderHold([0.0, 100.0], np.array([[0.0, slope * 100.0]]))
    source = builder.AddSystem(TrajectorySource(ramp))
    observer = builder.AddNamedSystem("observer", Observer(CONFIG))
    builder.Connect(source.get_output_port(), observer.GetInputPort("membrane_depth"))
    diagram = builder.Build()
    assert not observer.HasDirectFeedthrough(0, 0)
    simulator = Simulator(diagram)
    simulator.AdvanceTo(until)
    return observer, observer.GetMyContextFromRoot(simulator.get_context())


def test_observer_latches_after_its_delay_and_not_before():
    # 10 um/s reaches 60 um at t = 6 s: seen at the look at 6.0 s (or the next), stopped
    # one second later.
    observer, context = _run_ramp(6.95)
    assert observer.GetOutputPort("intervened").Eval(context)[0] == 0.0
    assert not observer.intervened(context)
    assert math.isnan(observer.GetOutputPort("intervention_time").Eval(context)[0])
    observer, context = _run_ramp(7.1)
    assert observer.GetOutputPort("intervened").Eval(context)[0] == 1.0
    assert observer.intervened(context)
    assert observer.intervention_time(context) == pytest.approx(7.0, abs=1.0 / 30.0 + 1e-9)


def test_observer_never_intervenes_without_damage():
    observer, context = _run_ramp(20.0, slope=2e-6)  # 40 um at the end: below 60 um
    assert observer.GetOutputPort("intervened").Eval(context)[0] == 0.0
