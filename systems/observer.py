"""The outcome observer: the human who stops a trial on significant membrane damage.

In the paper's experiments a person watches every trial and stops it by hand when
significant membrane damage is seen (outcome "human-intervened over-drill"). This block
plays that person from ground truth: it looks at the specimen's membrane depth (largest
penetration of the burr below the shell bottom plus abrasion wear, m) every
1/rate_hz s; the first look at which the depth is at least ``significant_damage_depth``
is the moment the damage is seen, and the trial is stopped ``reaction_delay`` s later
(at the first look at or after that time). Damage does not heal, so once seen the
intervention follows even if the input fell again. The latch never resets.

Thresholds: the specimen's membrane ruptures at 30 um (egg) / 20 um (mouse) of depth
(``MaterialConfig.membrane_rupture_depth``); a person only notices clear damage (a tear
with albumen or blood showing), so the default significant depth is twice the egg's
rupture depth: between the two, a rupture goes unseen and, if the controller then stops
by its criterion, the outcome is ``over_drill_model``, as in the paper.
"""

import dataclasses as dc
import math

import numpy as np
from pydrake.systems.framework import Context, DiscreteValues, EventStatus, LeafSystem


@dc.dataclass
class ObserverConfig:
    significant_damage_depth: float = 60e-6  # membrane depth a watching person sees as damage, m
    reaction_delay: float = 1.0  # from seeing the damage to stopping the trial, s
    rate_hz: float = 30.0  # how often the person looks (the camera's rate), Hz


# Discrete state layout: [intervened (0/1), time the damage was seen, intervention time];
# the times are NaN until they happen.
INTERVENED, SEEN_TIME, INTERVENTION_TIME = range(3)


def observer_step(
    observer_state: np.ndarray, membrane_depth: float, time: float, config: ObserverConfig
) -> np.ndarray:
    """One look by the observer at ``time`` (s) with the specimen's ``membrane_depth`` (m).

    ``observer_state`` (3,): [intervened, seen time (s, NaN), intervention time (s, NaN)].
    Returns the new state (module docstring).
    """
    new_state = np.array(observer_state, dtype=float)
    if new_state[INTERVENED] >= 0.5:
        return new_state
    if math.isnan(new_state[SEEN_TIME]) and membrane_depth >= config.significant_damage_depth:
        new_state[SEEN_TIME] = time
    seen = new_state[SEEN_TIME]
    # A tiny tolerance: looks fall on multiples of 1/rate_hz that are not exact in floats.
    if not math.isnan(seen) and time >= seen + config.reaction_delay - 1e-9:
        new_state[INTERVENED] = 1.0
        new_state[INTERVENTION_TIME] = time
    return new_state


class Observer(LeafSystem):
    """Plays the person who stops the trial on significant membrane damage.

    .. pydrake_system::

        name: observer
        input_ports:
        - membrane_depth
        output_ports:
        - intervened
        - intervention_time

    - ``membrane_depth`` (1, m): the specimen's largest membrane depth so far (ground
      truth; the observer is a world block, it may read it).
    - ``intervened`` (1, 0 or 1): latched 1 once the person has stopped the trial.
    - ``intervention_time`` (1, s): when it stopped the trial; NaN before.

    A periodic discrete update at ``rate_hz`` applies ``observer_step``; when that could
    change nothing (latched, or no damage seen yet nor now) it returns early and leaves the
    state as it was (Drake starts the update from the current values).
    """

    def __init__(self, config: ObserverConfig):
        super().__init__()
        self._config = config
        self._depth = self.DeclareVectorInputPort("membrane_depth", 1)
        self._state_index = self.DeclareDiscreteState(np.array([0.0, np.nan, np.nan]))
        self.DeclarePeriodicDiscreteUpdateEvent(1.0 / config.rate_hz, 0.0, self._update)
        self.DeclareVectorOutputPort(
            "intervened",
            1,
            lambda context, output: output.SetFromVector([self._value(context, INTERVENED)]),
            {self.xd_ticket()},
        )
        self.DeclareVectorOutputPort(
            "intervention_time",
            1,
            lambda context, output: output.SetFromVector([self._value(context, INTERVENTION_TIME)]),
            {self.xd_ticket()},
        )

    def _value(self, context: Context, index: int) -> float:
        return float(context.get_discrete_state(self._state_index).value()[index])

    def _update(self, context: Context, discrete_state: DiscreteValues) -> EventStatus:
        old = context.get_discrete_state(self._state_index).value()
        if old[INTERVENED] >= 0.5:
            return EventStatus.DidNothing()  # latched: observer_step would return old
        depth = float(self._depth.Eval(context)[0])
        if math.isnan(old[SEEN_TIME]) and depth < self._config.significant_damage_depth:
            return EventStatus.DidNothing()  # nothing seen yet, nor now: no change
        discrete_state.set_value(
            self._state_index, observer_step(old, depth, context.get_time(), self._config)
        )
        return EventStatus.Succeeded()

    def intervened(self, context: Context) -> bool:
        """Whether the person has stopped the trial (this system's context)."""
        return self._value(context, INTERVENED) >= 0.5

    def intervention_time(self, context: Context) -> float:
        """When the person stopped the trial, s; NaN if not (this system's context)."""
        return self._value(context, INTERVENTION_TIME)
