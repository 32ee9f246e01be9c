"""The force sensor under the clamp (ThinNANO-like, 128 Hz), simulated."""

import dataclasses as dc


@dc.dataclass
class ForceSensorConfig:
    rate_hz: float = 128.0  # sample rate, Hz
