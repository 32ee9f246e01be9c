"""Constrained model-predictive IK (osqp)."""

import dataclasses as dc


@dc.dataclass
class IkConfig:
    rate_hz: float = 50.0  # solve rate, Hz
    horizon: int = 5  # prediction horizon N (joint increments)
    theta_max_deg: float = 1.0  # tool axis within this angle of the drilling axis, deg
