"""The simulated specimen (egg or mouse skull): shell geometry, removal, force, truth."""

import dataclasses as dc


@dc.dataclass
class SpecimenConfig:
    kind: str = "egg"  # egg | mouse
    seed: int = 0  # seeds every random draw of the specimen
    tilt_deg: float = 8.0  # tilt of the surface cap with respect to F_R, deg
    thickness_mm: list[float] = dc.field(default_factory=lambda: [0.30, 0.38])  # shell range, mm
    curvature_radius_mm: float = 25.0  # radius of curvature of the surface cap, mm
