"""The supervisor: stop criterion, protective stops, retract, e-stop."""


import dataclasses as dc


@dc.dataclass
class SupervisorConfig:
    retract_distance: float = 0.002  # retract along the tool axis at a stop, m
