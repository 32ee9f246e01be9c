"""The simulated microscope camera: a top-down image of the specimen and the drill.

Optics. A pinhole at the camera frame ``X_R_C`` (Drake's convention: +z the optical axis,
down onto the specimen; +x image right; +y image bottom), focal length
``f = width * working_distance / field_of_view_width`` pixels, principal point at the image
centre ``((width - 1) / 2, (height - 1) / 2)`` (pixel centres at integer coordinates). At
construction every pixel's ray is intersected with the specimen's untouched outer surface
(fixed-point iteration on ``surface.height_and_normal`` on a coarse grid, interpolated,
then one exact evaluation per pixel; rays are within 2 deg of vertical). The groove's
depth (<= 0.45 mm) would move that point by under half a pixel and is ignored. Pixels
on the material annulus get a cell of the specimen grid (rows ``radii`` upsampled x2 by
linear interpolation, columns ``angles`` nearest), in column-major order so that the
pixels of a run of grid columns are one contiguous slice.

Scene (display RGB in [0, 1], kept as 8-bit counts with the specimen's white balance and
exposure folded in). Static, at construction: the specimen's albedo (seeded base colour,
mottling, grain, speckles; mouse: blood vessels in the bone, the suture lines of
``SpecimenModel.sutures``, wet darkening by ``SpecimenModel.moisture``); a key light of
seeded direction plus ambient, Lambert shading from the surface normals; glare (specular
off the surface with seeded micro-roughness: strong and spotty on wet bone); vignetting,
smooth illumination non-uniformity and dark sensor-dust spots; defocus blur growing with
the height off the focus plane (a curved mouse skull blurs towards the corners).

Per frame (``CameraModel.render``). The specimen layer (image, completion, annotation) is
cached and redrawn only on the grid columns whose removed depth (or ruptured membrane)
changed since the previous call (at 10 Hz the burr moves ~0.16 mm: a few % of the ring);
the result is the same whatever the call history. Redrawn: the cut's colour from the
completion c through a ramp (egg: chalky white cut, grey thin shell, the grey-pink
translucent membrane at c = 1; dry mouse: whiter with depth; wet mouse: a faint pink
darkening; mouse bone thinner than ``translucent_from`` lets the darker, redder dura show,
fully once through), weighted by ``groove_contrast``; relief shading and glints of
the groove's walls from the gradient of the removed depth; a ruptured membrane (egg
white / blood). Over it, each frame:

- bleeding (mouse): blood pools round active sites (``SpecimenState.bleeding_active``),
  spreading along the groove after ``bleeding_start`` and darkening as it clots;
- drilling powder beside the groove, released once the groove passes a particle and
  shown in a random subset of frames (egg: blown away by the air jet);
- the drill: a ball burr (``SpecimenModel.burr_radius``, centre ``tip - a * axis``) and a
  cylindrical shaft up along ``-axis`` (``shaft_radius``, ``shaft_length``; rounded top),
  ray cast per pixel and hidden by the shell's groove walls where the ball sits in the
  cut, Lambert + specular shading, and its soft shadow along the key light;
- optics blur (``blur_sigma_px``), sensor noise (read + shot; a seeded bank shifted by a
  generator seeded from the frame time), black level, exposure flicker.

Ground truth per frame (``Frame``): the completion of the surface point each pixel sees
(0 off the annulus; kept under the drill), the drill mask, and the paper's 6-class RGB
annotation (``perception.annotation.CLASS_COLOURS``): completion rounded to the nearest
quarter, the drill class over the drill.

Speed, 640 x 480, on this project's 2-core machine while drilling: see ``render``'s
measurements in the issue report (about 5-7 ms a frame uncontended; the first frame of
an already-cut state, which redraws the whole ring, about 20-35 ms).
"""

import dataclasses as dc
import time

import cv2
import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import Context, EventStatus, LeafSystem, State

from craniodrill.perception.annotation import CLASS_COLOURS
from craniodrill.systems.specimen import SpecimenModel, SpecimenState


@dc.dataclass
class AppearanceConfig:
    """How one specimen kind looks (defaults: the egg). Colours: display RGB in [0, 1]."""

    base_colour_low: list[float] = dc.field(
        default_factory=lambda: [0.80, 0.66, 0.52]
    )  # one end of the seeded surface colour range (brown egg), RGB 0..1
    base_colour_high: list[float] = dc.field(
        default_factory=lambda: [0.93, 0.90, 0.84]
    )  # the other end (white egg), RGB 0..1
    colour_jitter: float = 0.02  # seeded per-channel offset of the surface colour, RGB 0..1
    mottle_contrast: float = 0.05  # relative amplitude of the low-frequency mottling, 1
    mottle_scale: float = 0.8e-3  # size of the mottling blobs on the specimen, m
    grain_contrast: float = 0.035  # relative amplitude of the per-pixel grain, 1
    speckle_count: int = 1500  # pores / pigment spots in the field of view, 1
    speckle_radius_px: list[float] = dc.field(
        default_factory=lambda: [0.6, 2.2]
    )  # radius range of a speckle, px
    speckle_darkness: float = 0.18  # darkening at a speckle's centre (blue most), fraction
    vessel_contrast: float = 0.0  # tint strength of vessel-like lines in the bone, fraction
    vessel_colour: list[float] = dc.field(
        default_factory=lambda: [0.70, 0.30, 0.30]
    )  # colour factor of a vessel line, RGB 0..1
    suture_contrast: float = 0.0  # darkening along a suture line (model.sutures), fraction
    suture_line_width: float = 35e-6  # visible 1/e half-width of a suture line, m
    wet_darkening: float = 0.0  # surface darkening at full wetness (more in G, B), fraction
    groove_colour: list[float] = dc.field(
        default_factory=lambda: [0.95, 0.94, 0.91]
    )  # the fresh cut at c ~ 0.5 (egg: chalky inner calcite), RGB 0..1
    deep_colour: list[float] = dc.field(
        default_factory=lambda: [0.60, 0.58, 0.58]
    )  # thin remaining shell over the interior at c ~ 0.85, RGB 0..1
    through_colour: list[float] = dc.field(
        default_factory=lambda: [0.70, 0.60, 0.60]
    )  # membrane (egg) / dura (mouse) seen through the cut at c = 1, RGB 0..1
    groove_contrast: float = 0.75  # weight of the cut colour for c >= 0.35 (0: invisible), 1
    through_opacity: float = 0.9  # weight of the through colour at c = 1, 1
    translucent_from: float = 1.0  # completion where thinned bone starts to show the
    # through colour (colour and weight ramp to it from here; 1: only once through), 1
    wet_groove_colour: list[float] = dc.field(
        default_factory=lambda: [0.95, 0.94, 0.91]
    )  # groove_colour at full wetness (mouse), RGB 0..1
    wet_deep_colour: list[float] = dc.field(
        default_factory=lambda: [0.60, 0.58, 0.58]
    )  # deep_colour at full wetness, RGB 0..1
    wet_through_colour: list[float] = dc.field(
        default_factory=lambda: [0.70, 0.60, 0.60]
    )  # through_colour at full wetness, RGB 0..1
    wet_groove_contrast: float = 0.75  # groove_contrast at full wetness, 1
    groove_grain: float = 0.25  # relative per-pixel roughness of the cut's colour weight, 1
    relief_strength: float = 0.5  # shading of the groove walls, fraction of their true slope
    torn_colour: list[float] = dc.field(
        default_factory=lambda: [0.78, 0.74, 0.48]
    )  # ruptured membrane (egg white and yolk; mouse: blood), RGB 0..1
    glare_strength: float = 0.10  # specular highlight at full alignment (dry), fraction of white
    glare_sharpness: float = 25.0  # specular exponent (dry), 1
    wet_glare_strength: float = 0.10  # glare_strength at full wetness, fraction of white
    wet_glare_sharpness: float = 25.0  # glare_sharpness at full wetness, 1
    glare_roughness: float = 0.10  # micro-normal tilt that makes glare spotty, rad
    dust_count: int = 500  # powder particles beside the groove, 1
    dust_colour: list[float] = dc.field(
        default_factory=lambda: [0.97, 0.96, 0.94]
    )  # drilling powder, RGB 0..1
    dust_persistence: float = 0.45  # chance a released particle shows in a frame (air), 1
    dust_radius_px: list[float] = dc.field(
        default_factory=lambda: [0.7, 2.5]
    )  # radius range of a powder particle, px
    outside_colour: list[float] = dc.field(
        default_factory=lambda: [0.12, 0.12, 0.13]
    )  # beyond the specimen's surface cap (egg holder / mouse tissue), RGB 0..1


def _mouse_appearance() -> AppearanceConfig:
    return AppearanceConfig(
        base_colour_low=[0.80, 0.62, 0.58],
        base_colour_high=[0.93, 0.83, 0.79],
        colour_jitter=0.025,
        mottle_contrast=0.07,
        mottle_scale=0.5e-3,
        grain_contrast=0.045,
        speckle_count=2500,
        speckle_radius_px=[0.5, 1.6],
        speckle_darkness=0.10,
        vessel_contrast=0.22,
        vessel_colour=[0.75, 0.35, 0.35],
        suture_contrast=0.22,
        suture_line_width=35e-6,
        wet_darkening=0.12,
        groove_colour=[0.90, 0.83, 0.80],
        deep_colour=[0.97, 0.95, 0.94],
        through_colour=[0.66, 0.36, 0.36],
        groove_contrast=0.55,
        through_opacity=0.85,
        translucent_from=0.9,
        wet_groove_colour=[0.84, 0.66, 0.62],
        wet_deep_colour=[0.80, 0.60, 0.58],
        wet_through_colour=[0.60, 0.30, 0.30],
        wet_groove_contrast=0.22,
        groove_grain=0.35,
        relief_strength=0.35,
        torn_colour=[0.55, 0.08, 0.08],
        glare_strength=0.08,
        glare_sharpness=20.0,
        wet_glare_strength=0.85,
        wet_glare_sharpness=220.0,
        glare_roughness=0.16,
        dust_count=300,
        dust_colour=[0.94, 0.90, 0.88],
        dust_persistence=0.85,
        dust_radius_px=[0.7, 2.0],
        outside_colour=[0.42, 0.16, 0.13],
    )


@dc.dataclass
class CameraConfig:
    """The simulated microscope (``perception.camera`` in the scenario)."""

    width: int = 640  # image width, px
    height: int = 480  # image height, px
    rate_hz: float = 10.0  # frame rate, Hz
    field_of_view_width: float = 0.012  # horizontal field of view at the working distance, m
    working_distance: float = 0.200  # camera-to-apex distance where that field holds, m
    seed_offset: int = 0  # camera seed = specimen seed + this, 1
    blur_sigma_px: float = 0.7  # Gaussian blur of the optics (0: off), px
    defocus_px_per_mm: float = 1.0  # extra blur of the static scene per mm off focus, px/mm
    read_noise: float = 2.0  # sensor noise std at black, 8-bit counts
    shot_noise: float = 0.015  # extra noise std per count of signal (affine model), 1
    black_level: float = 3.0  # sensor pedestal, 8-bit counts
    exposure_range: list[float] = dc.field(
        default_factory=lambda: [0.85, 1.10]
    )  # seeded exposure of a specimen's session, 1
    exposure_flicker: float = 0.01  # per-frame relative exposure jitter (std), 1
    white_balance_range: list[float] = dc.field(
        default_factory=lambda: [0.92, 1.08]
    )  # seeded red and blue gains relative to green, 1
    light_elevation_deg: list[float] = dc.field(
        default_factory=lambda: [50.0, 75.0]
    )  # seeded elevation of the key light (azimuth: any), deg
    ambient_range: list[float] = dc.field(
        default_factory=lambda: [0.30, 0.50]
    )  # seeded ambient light, fraction of the total on a level surface, 1
    vignetting_range: list[float] = dc.field(
        default_factory=lambda: [0.05, 0.30]
    )  # seeded brightness loss at the image corners, fraction
    illumination_nonuniformity: float = 0.05  # amplitude of a smooth lighting field, fraction
    sensor_dust_count: int = 6  # soft dark spots of dust on the sensor / lens, 1
    sensor_dust_radius_px: list[float] = dc.field(
        default_factory=lambda: [5.0, 18.0]
    )  # radius range of a sensor-dust spot, px
    sensor_dust_darkness: list[float] = dc.field(
        default_factory=lambda: [0.03, 0.12]
    )  # darkening range at a spot's centre, fraction
    shaft_radius: float = 0.4e-3  # ASSUMED radius of the burr's shaft, m
    # Shaft drawn above the ball centre (the handpiece beyond is out of view), m.
    shaft_length: float = 10e-3
    shaft_colour: list[float] = dc.field(
        default_factory=lambda: [0.62, 0.62, 0.64]
    )  # steel shaft albedo, RGB 0..1
    burr_colour: list[float] = dc.field(
        default_factory=lambda: [0.42, 0.42, 0.44]
    )  # carbide burr head albedo, RGB 0..1
    drill_specular: float = 0.8  # specular highlight of the drill, fraction of white
    drill_shininess: float = 40.0  # specular exponent of the drill, 1
    shadow_strength: float = 0.35  # darkening in the drill's shadow, fraction
    blood_colour: list[float] = dc.field(
        default_factory=lambda: [0.55, 0.06, 0.05]
    )  # fresh blood, RGB 0..1
    clotted_blood_colour: list[float] = dc.field(
        default_factory=lambda: [0.30, 0.05, 0.04]
    )  # clotted blood, RGB 0..1
    blood_opacity: float = 0.9  # opacity of a bleed's pool at its centre in the groove, 1
    bleeding_spread_s: float = 5.0  # time a bleed takes to reach its full radius, s
    blood_clot_s: float = 60.0  # time a bleed takes to darken to the clotted colour, s
    blood_stretch: float = 1.8  # a bleed's extent along the groove over its radial extent, 1
    ring_half_width_burr_radii: float = 2.0  # dataset "ring" half width, burr radii
    egg: AppearanceConfig = dc.field(default_factory=AppearanceConfig)  # egg appearance
    mouse: AppearanceConfig = dc.field(default_factory=_mouse_appearance)  # mouse appearance


def appearance_of(config: CameraConfig, kind: str) -> AppearanceConfig:
    """The appearance constants of specimen ``kind``."""
    if kind == "egg":
        return config.egg
    if kind == "mouse":
        return config.mouse
    raise ValueError(f"perception.camera: unknown specimen kind '{kind}' (egg, mouse)")


def default_camera_pose() -> np.ndarray:
    """X_R_C of ``models/top_camera.sdf`` welded 0.300 m above F_R (4 x 4): looking down."""
    pose = np.eye(4)
    pose[:3, :3] = np.diag([1.0, -1.0, -1.0])  # roll pi: +z down, +y image bottom = -y of F_R
    pose[2, 3] = 0.300
    return pose


def pose_matrix(pose) -> np.ndarray:
    """A 4 x 4 homogeneous matrix from a RigidTransform(-like) or a 4 x 4 array."""
    if hasattr(pose, "GetAsMatrix4"):
        return np.asarray(pose.GetAsMatrix4(), dtype=float)
    matrix = np.asarray(pose, dtype=float)
    if matrix.shape != (4, 4):
        raise ValueError(f"camera: a pose must be a RigidTransform or 4 x 4, got {matrix.shape}")
    return matrix


# Annotation classes in completion order (index = completion quarter).
_QUARTER_CLASSES = ("drilled_0", "drilled_25", "drilled_50", "drilled_75", "drilled_100")
QUARTER_COLOURS = np.array([CLASS_COLOURS[name] for name in _QUARTER_CLASSES], dtype=np.uint8)
DRILL_COLOUR = np.array(CLASS_COLOURS["drill"], dtype=np.uint8)


def completion_quarter(completion: np.ndarray) -> np.ndarray:
    """Completion rounded to the nearest quarter, as an index 0..4 (c < 0.125 -> 0,
    0.125 <= c < 0.375 -> 1, ..., c >= 0.875 -> 4). Exact for float32 or float64 input
    (x 4 + 0.5 is exact in float64)."""
    quarter = np.clip(np.asarray(completion, dtype=np.float64), 0.0, 1.0) * 4.0 + 0.5
    return quarter.astype(np.uint8)  # truncation = floor for these non-negative values


def annotation_from(completion: np.ndarray, drill_mask: np.ndarray) -> np.ndarray:
    """The 6-class RGB annotation (H x W x 3 uint8) of a completion map and a drill mask."""
    annotation = QUARTER_COLOURS[completion_quarter(completion)]
    annotation[np.asarray(drill_mask, dtype=bool)] = DRILL_COLOUR
    return annotation


class Frame:
    """One rendered frame and its ground truth (arrays are read-only and shared by copies).

    ``rgb`` (H, W, 3) uint8; ``completion`` (H, W) float32 in [0, 1] (0 off the annulus,
    the specimen's value also under the drill); ``drill_mask`` (H, W) bool; ``annotation``
    (H, W, 3) uint8 in ``CLASS_COLOURS``; ``time_s`` the frame's time, s.
    """

    def __init__(self, time_s, rgb, completion, drill_mask, annotation):
        self.time_s = float(time_s)
        self.rgb, self.completion = rgb, completion
        self.drill_mask, self.annotation = drill_mask, annotation
        for array in (rgb, completion, drill_mask, annotation):
            array.flags.writeable = False

    @classmethod
    def blank(cls, width: int, height: int) -> "Frame":
        return cls(
            -1.0,
            np.zeros((height, width, 3), np.uint8),
            np.zeros((height, width), np.float32),
            np.zeros((height, width), bool),
            np.zeros((height, width, 3), np.uint8),
        )

    def __deepcopy__(self, memo: dict) -> "Frame":
        # Drake copies abstract state twice per update: share the read-only arrays.
        return Frame(self.time_s, self.rgb, self.completion, self.drill_mask, self.annotation)


def _rng(seed: int, stream: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed) & 0x7FFFFFFF, 7717, stream]))


# Component ids of the camera's seeded streams (independent draws per component).
_STREAM_LIGHT, _STREAM_TEXTURE, _STREAM_GLARE, _STREAM_DUST, _STREAM_BLOOD = range(5)
_STREAM_NOISE, _STREAM_GRAIN = 5, 6
_CIRCLE_COS = np.cos(np.linspace(0.0, 2.0 * np.pi, 24, endpoint=False))  # drill outline
_CIRCLE_SIN = np.sin(np.linspace(0.0, 2.0 * np.pi, 24, endpoint=False))
_AXES6 = np.vstack([np.eye(3), -np.eye(3)])
_NOISE_PAD = 32  # the noise bank is this much larger than the image (per-frame shifts), px
_DEFOCUS_LEVELS = (0.0, 1.0, 2.0, 4.0, 8.0)  # blur sigmas blended for the defocus, px


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], scale_px: float):
    """Zero-mean, unit-std smooth noise with features of about ``scale_px`` pixels."""
    height, width = shape
    step = max(scale_px, 1.0)
    coarse = rng.standard_normal(
        (int(np.ceil(height / step)) + 3, int(np.ceil(width / step)) + 3)
    ).astype(np.float32)
    big = cv2.resize(
        coarse,
        (int(round((coarse.shape[1] - 1) * step)), int(round((coarse.shape[0] - 1) * step))),
        interpolation=cv2.INTER_CUBIC,
    )
    field = big[:height, :width]
    return (field - field.mean()) / max(float(field.std()), 1e-6)


def _ray_drill_hits(origin, directions, centre, up, ball_radius, shaft_radius, shaft_length):
    """First hits (t > 0) of the rays ``origin + t * directions`` (one origin (3,), unit
    directions (n, 3)) with the drill: a ball at ``centre`` and a shaft cylinder from
    ``centre`` along the unit ``up``, closed by a cap at ``shaft_length``.

    Returns ``t`` (n,) (inf: a miss) and the part hit (0 ball, 1 shaft side, 2 cap).
    """
    d = directions
    w = np.asarray(origin, dtype=float) - centre
    with np.errstate(invalid="ignore", divide="ignore"):
        # Ball: |w + t d|^2 = a^2.
        b = d @ w
        disc = b * b - (float(w @ w) - ball_radius**2)
        t_ball = -b - np.sqrt(disc)
        t_ball[~(t_ball > 0.0)] = np.inf  # misses (NaN) and hits behind
        # Shaft side: across the axis |wp + t dp| = r with dp = d - du up, |dp|^2 = 1 - du^2.
        du = d @ up
        wu = float(w @ up)
        wp = w - wu * up
        wp2 = float(wp @ wp)
        a2 = 1.0 - du * du
        b2 = d @ wp  # = dp . wp (wp is across the axis)
        t_side = (-b2 - np.sqrt(b2 * b2 - a2 * (wp2 - shaft_radius**2))) / a2
        along = wu + t_side * du
        t_side[~((t_side > 0.0) & (along >= 0.0) & (along <= shaft_length))] = np.inf
        # Cap at the top of the drawn shaft.
        t_cap = (shaft_length - wu) / du
        across2 = wp2 + 2.0 * t_cap * b2 + t_cap * t_cap * a2
        t_cap[~((t_cap > 0.0) & (across2 <= shaft_radius**2))] = np.inf
    t = np.minimum(np.minimum(t_ball, t_side), t_cap)
    part = np.where(t == t_ball, 0, np.where(t == t_side, 1, 2))
    return t, part


def _drill_normals(points, part, centre, up, ball_radius, shaft_radius):
    """Unit outward normals (n, 3) of the drill at surface points (n, 3) of each part."""
    offset = points - centre
    along = offset @ up
    across = offset - along[:, None] * up
    normal = np.where(
        (part == 0)[:, None],
        offset / ball_radius,
        across / shaft_radius,
    )
    # The shank's end is rounded off (a dome): its highlight is a spot, not a flat disc.
    cap = part == 2
    if cap.any():
        dome = up + (0.8 / shaft_radius) * across[cap]
        normal[cap] = dome / np.sqrt(np.einsum("ij,ij->i", dome, dome))[:, None]
    return normal


# Completion that counts as cut through: ``specimen._completion``'s rule (private there),
# checked against ``SpecimenModel.completion_map`` by the tests.
_THROUGH = 1.0 - 1e-9


class CameraModel:
    """The camera's math (numpy + OpenCV): precomputed optics and scene, ``render`` per frame.

    ``specimen``: the SpecimenModel seen; ``X_R_C``: camera pose in F_R (RigidTransform or
    4 x 4; default ``default_camera_pose()``); ``config``: CameraConfig; ``seed``: the
    camera's seed (default: specimen seed + ``config.seed_offset``).
    """

    def __init__(
        self,
        specimen: SpecimenModel,
        X_R_C=None,
        config: CameraConfig | None = None,
        seed: int | None = None,
    ):
        self.specimen = specimen
        self.config = config if config is not None else CameraConfig()
        self.appearance = appearance_of(self.config, specimen.config.kind)
        self.seed = int(specimen.config.seed + self.config.seed_offset if seed is None else seed)
        pose = pose_matrix(default_camera_pose() if X_R_C is None else X_R_C)
        self.R_RC, self.p_RC = pose[:3, :3].copy(), pose[:3, 3].copy()
        cfg = self.config
        self.width, self.height = int(cfg.width), int(cfg.height)
        self.focal_px = cfg.width * cfg.working_distance / cfg.field_of_view_width
        self.principal_point = np.array([(cfg.width - 1) / 2.0, (cfg.height - 1) / 2.0])
        self.moisture = float(specimen.moisture)
        self._make_rays()
        self._make_ring_index()
        self._make_lighting()
        self._make_scene()
        self._make_grid_constants()
        self._make_ramp()
        self._make_dust()
        self._make_bleeds()
        self._make_noise()
        self._cached_removed: np.ndarray | None = None  # the specimen layer's state
        self._cached_membrane: np.ndarray | None = None

    # -- optics ----------------------------------------------------------------------------

    def project_points(self, points_R: np.ndarray) -> np.ndarray:
        """(k, 2) pixel coordinates (u right, v down) of (k, 3) points in F_R, m."""
        points = np.asarray(points_R, dtype=float).reshape(-1, 3)
        p_C = (points - self.p_RC) @ self.R_RC  # rows of R_CR (p - p_RC)
        return self.focal_px * p_C[:, :2] / p_C[:, 2:3] + self.principal_point

    def pixel_rays(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Unit ray directions in F_R (..., 3) through pixel coordinates (u, v)."""
        x = (np.asarray(u, dtype=float) - self.principal_point[0]) / self.focal_px
        y = (np.asarray(v, dtype=float) - self.principal_point[1]) / self.focal_px
        d_R = np.stack([x, y, np.ones_like(x)], -1) @ self.R_RC.T
        return d_R / np.linalg.norm(d_R, axis=-1, keepdims=True)

    def circle_px(self) -> tuple[float, float, float]:
        """Centre (cx, cy) and mean radius r of the circle on the surface, projected, px."""
        sp = self.specimen
        heights = sp.top0[sp.middle_row, :: sp.config.grid_cells_per_point]
        pixels = self.project_points(np.column_stack([sp.circle_points(), heights]))
        centre = pixels.mean(axis=0)
        radius = float(np.mean(np.linalg.norm(pixels - centre, axis=1)))
        return float(centre[0]), float(centre[1]), radius

    def ring_half_width_px(self) -> float:
        """Half width of the dataset's "ring" round the projected circle, px."""
        sp = self.specimen
        depth = float(
            (np.array([*sp.center, np.mean(sp.top0[sp.middle_row])]) - self.p_RC) @ self.R_RC[:, 2]
        )
        half_width = self.config.ring_half_width_burr_radii * sp.burr_radius
        return float(half_width * self.focal_px / depth)

    def _make_rays(self) -> None:
        """Each pixel's ray and the untouched surface point it sees."""
        h, w, sp = self.height, self.width, self.specimen
        v, u = np.mgrid[0:h, 0:w].astype(float)
        self._rays = self.pixel_rays(u, v)
        # The height along the rays is smooth: iterate on a coarse grid, interpolate, and
        # finish with one exact evaluation per pixel.
        step = 8
        coarse_h, coarse_w = -(-h // step), -(-w // step)
        cv_, cu = np.mgrid[0:coarse_h, 0:coarse_w].astype(float)
        coarse_rays = self.pixel_rays(
            (cu + 0.5) * w / coarse_w - 0.5, (cv_ + 0.5) * h / coarse_h - 0.5
        )
        floor = float(np.min(sp.top0)) - 5e-3
        z = np.full(cu.shape, float(np.mean(sp.top0)))
        for _ in range(4):
            x, y = self._along_rays(coarse_rays, z)
            height = sp.surface_height(x, y)
            z = np.where(np.isfinite(height) & (height > floor), height, floor)
        z = cv2.resize(z, (w, h), interpolation=cv2.INTER_LINEAR)
        x, y = self._along_rays(self._rays, z)
        height, normal = sp.surface.height_and_normal(x, y)
        valid = np.isfinite(height) & (height > floor)
        self.on_specimen = valid  # False: beyond the surface cap (holder / tissue)
        self.surface_xyz = np.stack([x, y, np.where(valid, height, floor)], -1)  # F_R, m
        self.surface_normal = np.where(valid[..., None], normal, np.array([0.0, 0.0, 1.0]))
        self._surface_z = np.where(valid, height, -np.inf)

    def _along_rays(self, rays: np.ndarray, z: np.ndarray):
        scale = (z - self.p_RC[2]) / rays[..., 2]
        return self.p_RC[0] + scale * rays[..., 0], self.p_RC[1] + scale * rays[..., 1]

    def _make_ring_index(self) -> None:
        sp = self.specimen
        dx = self.surface_xyz[..., 0] - sp.center[0]
        dy = self.surface_xyz[..., 1] - sp.center[1]
        radius, angle = np.hypot(dx, dy), np.arctan2(dy, dx)
        half = sp.config.grid_half_width + 0.5 * sp.radial_step
        on_ring = self.on_specimen & (np.abs(radius - sp.circle_radius) <= half)
        self.n_rows_up = 2 * sp.n_radial - 1
        row_up = np.rint((radius - sp.radii[0]) / (0.5 * sp.radial_step))
        row_up = np.clip(row_up, 0, self.n_rows_up - 1).astype(np.intp)
        column = np.rint((angle + np.pi) / sp.angle_step).astype(np.intp) % sp.n_angular
        pixels = np.flatnonzero(on_ring)
        # Column-major order: the pixels of grid columns [i, j) are one contiguous run.
        order = np.argsort((column * self.n_rows_up + row_up).ravel()[pixels], kind="stable")
        self._ring_pixel = pixels[order]  # flat pixel index
        self._ring_row = row_up.ravel()[self._ring_pixel]  # upsampled grid row
        self._ring_column = column.ravel()[self._ring_pixel]  # grid column
        self._column_start = np.searchsorted(self._ring_column, np.arange(sp.n_angular + 1))
        self._cell_of_pixel = np.where(on_ring, row_up * sp.n_angular + column, -1)

    # -- lighting --------------------------------------------------------------------------

    def _make_lighting(self) -> None:
        cfg, rng = self.config, _rng(self.seed, _STREAM_LIGHT)
        azimuth = rng.uniform(-np.pi, np.pi)
        elevation = np.radians(rng.uniform(*cfg.light_elevation_deg))
        self.light_direction = np.array(
            [
                np.cos(elevation) * np.cos(azimuth),
                np.cos(elevation) * np.sin(azimuth),
                np.sin(elevation),
            ]
        )
        self.ambient = float(rng.uniform(*cfg.ambient_range))
        exposure = rng.uniform(*cfg.exposure_range)
        balance = rng.uniform(*cfg.white_balance_range, size=2)
        # Colours are kept in 8-bit counts with white balance and exposure folded in.
        self.colour_gain = (255.0 * exposure * np.array([balance[0], 1.0, balance[1]])).astype(
            np.float32
        )
        h, w = self.height, self.width
        v, u = np.mgrid[0:h, 0:w].astype(np.float32)
        corner2 = ((w - 1) / 2.0) ** 2 + ((h - 1) / 2.0) ** 2
        rho2 = ((u - (w - 1) / 2.0) ** 2 + (v - (h - 1) / 2.0) ** 2) / corner2
        vignetting = 1.0 - rng.uniform(*cfg.vignetting_range) * rho2
        uneven = 1.0 + cfg.illumination_nonuniformity * _smooth_noise(rng, (h, w), 160.0)
        illumination = (vignetting * uneven).astype(np.float32)
        for _ in range(int(cfg.sensor_dust_count)):
            radius = rng.uniform(*cfg.sensor_dust_radius_px)
            cu, cv_ = rng.uniform(0, w), rng.uniform(0, h)
            darkness = rng.uniform(*cfg.sensor_dust_darkness)
            reach = int(2.0 * radius) + 2
            u0, v0 = max(int(cu) - reach, 0), max(int(cv_) - reach, 0)
            u1, v1 = min(int(cu) + reach, w), min(int(cv_) + reach, h)
            spot = np.zeros((v1 - v0, u1 - u0), np.float32)
            cv2.circle(spot, (int(cu) - u0, int(cv_) - v0), int(radius), 1.0, -1, cv2.LINE_AA)
            spot = cv2.GaussianBlur(spot, (0, 0), 0.4 * radius)
            illumination[v0:v1, u0:u1] *= 1.0 - darkness * spot
        # Light reaching the sensor from anything in view (the drill included).
        self._illumination = illumination
        self._diffuse_scale = 1.0 - self.ambient
        self._level_shading = self.ambient + self._diffuse_scale * float(self.light_direction[2])

    def _shading(self, normal: np.ndarray) -> np.ndarray:
        """Ambient + Lambert shading, 1 on a level surface."""
        lambert = np.maximum(normal @ self.light_direction, 0.0)
        return (self.ambient + self._diffuse_scale * lambert) / self._level_shading

    def _glare_parameters(self) -> tuple[float, float]:
        look, m = self.appearance, self.moisture
        strength = (1.0 - m) * look.glare_strength + m * look.wet_glare_strength
        sharpness = np.exp(
            (1.0 - m) * np.log(look.glare_sharpness) + m * np.log(look.wet_glare_sharpness)
        )
        return float(strength), float(sharpness)

    # -- static scene ----------------------------------------------------------------------

    def _make_albedo(self, rng: np.random.Generator) -> np.ndarray:
        """The specimen's surface colour (H, W, 3) in [0, 1]."""
        look, sp = self.appearance, self.specimen
        h, w = self.height, self.width
        metres_per_px = self.config.working_distance / self.focal_px
        low, high = np.asarray(look.base_colour_low), np.asarray(look.base_colour_high)
        colour = low + rng.uniform() * (high - low)
        colour += rng.uniform(-look.colour_jitter, look.colour_jitter, 3)
        colour *= 1.0 - look.wet_darkening * self.moisture * np.array([0.6, 1.0, 1.0])
        brightness = 1.0 + look.mottle_contrast * _smooth_noise(
            rng, (h, w), look.mottle_scale / metres_per_px
        )
        grain = cv2.GaussianBlur(rng.standard_normal((h, w), dtype=np.float32), (0, 0), 0.6)
        brightness += (1.6 * look.grain_contrast) * grain
        speckles = np.zeros((h, w), np.float32)
        for _ in range(int(look.speckle_count)):
            centre = (int(rng.uniform(0, w)), int(rng.uniform(0, h)))
            radius = max(int(round(rng.uniform(*look.speckle_radius_px))), 1)
            cv2.circle(speckles, centre, radius, float(rng.uniform(0.4, 1.0)), -1)
        speckles = cv2.GaussianBlur(speckles, (0, 0), 0.7)
        albedo = brightness[..., None] * colour.astype(np.float32)
        albedo *= 1.0 - look.speckle_darkness * speckles[..., None] * np.array(
            [0.75, 1.0, 1.2], np.float32
        )
        if look.vessel_contrast > 0.0:
            vessels = np.zeros((h, w), np.float32)
            for scale, width in ((0.6e-3, 0.05), (0.25e-3, 0.035)):
                field = _smooth_noise(rng, (h, w), scale / metres_per_px)
                vessels = np.maximum(vessels, np.exp(-((field / width) ** 2)))
            albedo *= 1.0 - look.vessel_contrast * vessels[..., None] * (
                1.0 - np.asarray(look.vessel_colour, np.float32)
            )
        if look.suture_contrast > 0.0 and sp.sutures:
            x = (self.surface_xyz[..., 0] - sp.center[0]).astype(np.float32)
            y = (self.surface_xyz[..., 1] - sp.center[1]).astype(np.float32)
            wiggle = 40e-6 * _smooth_noise(rng, (h, w), 0.12e-3 / metres_per_px)
            ridge_width = max(float(sp.material.suture_width), 1e-6)
            for direction, offset in sp.sutures:
                distance = -np.sin(direction) * x + np.cos(direction) * y - offset + wiggle
                line = np.exp(-((distance / look.suture_line_width) ** 2))
                band = np.exp(-((distance / ridge_width) ** 2))
                albedo *= (1.0 - look.suture_contrast * line - 0.03 * band)[..., None]
        outside = np.asarray(look.outside_colour, np.float32) * brightness[..., None]
        return np.where(self.on_specimen[..., None], albedo, outside)

    def _make_glare(self, rng: np.random.Generator) -> np.ndarray:
        """Specular highlight (H, W), fraction of white: spotty on wet bone."""
        h, w, look = self.height, self.width, self.appearance
        strength, sharpness = self._glare_parameters()
        micro = self.surface_normal.astype(np.float32)
        micro[..., 0] += look.glare_roughness * _smooth_noise(rng, (h, w), 5.0)
        micro[..., 1] += look.glare_roughness * _smooth_noise(rng, (h, w), 5.0)
        half = (self.light_direction - self._rays).astype(np.float32)
        half /= np.linalg.norm(half, axis=-1, keepdims=True)
        n_dot_h = np.sum(micro * half, -1) / np.linalg.norm(micro, axis=-1)
        patches = np.clip(0.6 + 0.6 * _smooth_noise(rng, (h, w), 25.0), 0.0, 1.0)
        glare = strength * np.exp(-sharpness * (1.0 - np.clip(n_dot_h, 0.0, 1.0))) * patches
        self._glint_patches = (0.5 + patches).astype(np.float32)  # groove glints follow them
        return np.where(self.on_specimen, glare, 0.0).astype(np.float32)

    def _make_scene(self) -> None:
        """Base image (3, H, W) uint8 of the untouched specimen, and the ring's statics."""
        look, sp, cfg = self.appearance, self.specimen, self.config
        rng = _rng(self.seed, _STREAM_TEXTURE)
        albedo = self._make_albedo(rng)
        glare = self._make_glare(_rng(self.seed, _STREAM_GLARE))
        focus = float(np.mean(sp.top0[sp.middle_row]))
        sigma = cfg.defocus_px_per_mm * 1e3 * np.abs(self.surface_xyz[..., 2] - focus)
        albedo, glare = _defocus(albedo.astype(np.float32), glare, sigma.astype(np.float32))
        light = (self._shading(self.surface_normal) * self._illumination).astype(np.float32)
        gain = self.colour_gain
        lit = albedo * (light[..., None] * gain) + glare[..., None] * gain  # (H, W, 3) counts
        self._light = light  # (H, W) diffuse light on the specimen
        self._base_planes = np.ascontiguousarray(
            cv2.convertScaleAbs(lit.astype(np.float32)).transpose(2, 0, 1)
        )
        ring = self._ring_pixel
        self._ring_lit = np.ascontiguousarray(
            (albedo.reshape(-1, 3)[ring] * (light.ravel()[ring, None] * gain)).T
        )  # (3, k) albedo x light, counts
        self._ring_light = light.ravel()[ring].copy()
        self._ring_glare = glare.ravel()[ring].copy()
        self._ring_glint = self._glint_patches.ravel()[ring].copy()
        grain = 1.0 + look.groove_grain * _smooth_noise(
            _rng(self.seed, _STREAM_GRAIN), (self.height, self.width), 1.5
        )
        self._ring_grain = np.clip(grain.ravel()[ring], 0.0, None).astype(np.float32)

    def _make_grid_constants(self) -> None:
        """Per grid cell: the untouched slope, view half-vector, shading and glint."""
        sp = self.specimen
        _, normal = sp.surface.height_and_normal(sp.grid_x, sp.grid_y)
        self._g0x = (-normal[..., 0] / normal[..., 2]).astype(np.float32)  # d top0 / dx
        self._g0y = (-normal[..., 1] / normal[..., 2]).astype(np.float32)
        self._cos = np.cos(sp.angles).astype(np.float32)[None, :]
        self._sin = np.sin(sp.angles).astype(np.float32)[None, :]
        self._inv_r = (1.0 / sp.radii).astype(np.float32)[:, None]
        points = np.stack([sp.grid_x, sp.grid_y, sp.top0], -1)
        view = self.p_RC - points
        view /= np.linalg.norm(view, axis=-1, keepdims=True)
        half = self.light_direction + view
        half /= np.linalg.norm(half, axis=-1, keepdims=True)
        self._half = [half[..., k].astype(np.float32) for k in range(3)]
        strength, sharpness = self._glare_parameters()
        self._glint_strength, self._glint_sharpness = strength, sharpness
        n_dot_h = np.clip(np.sum(normal * half, -1), 0.0, 1.0)
        self._spec0 = np.exp(-sharpness * (1.0 - n_dot_h)).astype(np.float32)
        self._inv_shade0 = (1.0 / self._shading(normal)).astype(np.float32)
        self._light32 = [float(value) for value in self.light_direction]
        self._vertical_thickness = sp.vertical_thickness

    def _make_ramp(self) -> None:
        """Cut colour (counts, (3, 256)) and its weight against completion (256,)."""
        look, m = self.appearance, self.moisture

        def mix(dry, wet):
            return (1.0 - m) * np.asarray(dry, float) + m * np.asarray(wet, float)

        groove = mix(look.groove_colour, look.wet_groove_colour)
        deep = mix(look.deep_colour, look.wet_deep_colour)
        through = mix(look.through_colour, look.wet_through_colour)
        contrast = float(mix(look.groove_contrast, look.wet_groove_contrast))
        c = np.linspace(0.0, 1.0, 256)
        translucent = float(look.translucent_from)
        if not 0.85 < translucent <= 1.0:
            raise ValueError(
                f"perception.camera.{self.specimen.config.kind}.translucent_from: "
                f"{translucent} is not in (0.85, 1]"
            )
        # Thin bone lets the dura (with its blood) show through before the cut is through; a
        # thin eggshell over its membrane shows nothing until it is through (1.0).
        knots = [0.0, 0.5, 0.85, min(0.97, translucent), 1.0]
        colours = np.stack([groove, groove, deep, deep, through])
        table = np.stack([np.interp(c, knots, colours[:, k]) for k in range(3)])
        self._ramp_colour = (table * self.colour_gain[:, None]).astype(np.float32)
        weight = np.interp(c, [0.0, 0.35, 1.0], [0.0, contrast, contrast])
        if translucent < 1.0:
            rising = c > translucent
            weight[rising] = contrast + (look.through_opacity - contrast) * (
                (c[rising] - translucent) / (1.0 - translucent)
            )
        weight[-1] = look.through_opacity  # c = 1 (cut through): the membrane shows
        self._ramp_weight = weight.astype(np.float32)
        self._torn_counts = (np.asarray(look.torn_colour) * self.colour_gain).astype(np.float32)

    def _make_dust(self) -> None:
        """Powder particles beside the groove: pixels, opacity, release threshold."""
        look, sp = self.appearance, self.specimen
        rng = _rng(self.seed, _STREAM_DUST)
        count = int(look.dust_count)
        angle = rng.uniform(-np.pi, np.pi, count)
        side = rng.choice([-1.0, 1.0], count)
        spread = 0.9 + np.abs(rng.normal(0.0, 1.0, count))
        radial = sp.circle_radius + side * sp.burr_radius * spread
        x = sp.center[0] + radial * np.cos(angle)
        y = sp.center[1] + radial * np.sin(angle)
        z = sp.surface_height(x, y)
        keep = np.isfinite(z)
        pixels = self.project_points(np.column_stack([x, y, np.where(keep, z, 0.0)]))
        self._dust_point = np.rint((angle + np.pi) / (2.0 * np.pi / sp.n)).astype(int) % sp.n
        self._dust_threshold = rng.uniform(0.05, 0.6, count)
        radii = rng.uniform(*look.dust_radius_px, count)
        opacity = rng.uniform(0.5, 0.95, count)
        flat, ids, alphas = [], [], []
        for i in np.flatnonzero(keep):
            reach = int(np.ceil(radii[i]))
            offsets = np.arange(-reach, reach + 1)
            pu = np.rint(pixels[i, 0]) + offsets[None, :]
            pv = np.rint(pixels[i, 1]) + offsets[:, None]
            falloff = 1.0 - ((pu - pixels[i, 0]) ** 2 + (pv - pixels[i, 1]) ** 2) / radii[i] ** 2
            inside = (falloff > 0) & (pu >= 0) & (pu < self.width) & (pv >= 0) & (pv < self.height)
            pu, pv = np.broadcast_arrays(pu, pv)
            flat.append((pv[inside] * self.width + pu[inside]).astype(np.intp))
            ids.append(np.full(int(inside.sum()), i))
            alphas.append(np.sqrt(falloff[inside]) * opacity[i])
        self._dust_pixel = np.concatenate(flat) if flat else np.zeros(0, np.intp)
        self._dust_id = np.concatenate(ids) if ids else np.zeros(0, int)
        self._dust_alpha = (np.concatenate(alphas) if alphas else np.zeros(0)).astype(np.float32)
        dust_light = self._light.ravel()[self._dust_pixel]
        self._dust_target = (
            np.asarray(look.dust_colour, np.float32)[:, None] * self.colour_gain[:, None]
        ) * dust_light[None, :]  # (3, pixels) lit powder colour, counts

    def _make_bleeds(self) -> None:
        """Per bleeding site: its pixel box, normalised distance field and blood glints."""
        sp, cfg = self.specimen, self.config
        rng = _rng(self.seed, _STREAM_BLOOD)
        self._bleeds = []
        radius = float(sp.material.bleeding_radius)
        stretch = cfg.blood_stretch
        strength, _ = self._glare_parameters()
        for sx, sy in np.asarray(sp.bleeding_xy, dtype=float).reshape(-1, 2):
            z = float(sp.surface_height(np.array(sx), np.array(sy)))
            reach = radius * stretch * 1.3
            corners = np.array(
                [[sx + ex * reach, sy + ey * reach, z] for ex in (-1, 1) for ey in (-1, 1)]
            )
            box = self.project_points(corners)
            u0, v0 = np.maximum(np.floor(box.min(axis=0)).astype(int), 0)
            u1 = min(int(np.ceil(box[:, 0].max())) + 1, self.width)
            v1 = min(int(np.ceil(box[:, 1].max())) + 1, self.height)
            if u1 <= u0 or v1 <= v0:
                self._bleeds.append(None)
                continue
            region = (slice(v0, v1), slice(u0, u1))
            px = self.surface_xyz[region][..., 0] - sx
            py = self.surface_xyz[region][..., 1] - sy
            radial = np.array([sx - sp.center[0], sy - sp.center[1]])
            radial /= max(float(np.linalg.norm(radial)), 1e-12)
            across = px * radial[0] + py * radial[1]
            along = -px * radial[1] + py * radial[0]
            distance = np.hypot(across, along / stretch) / radius
            # Ragged edge and a pool surface with a few glints.
            distance *= 1.0 + 0.2 * _smooth_noise(rng, distance.shape, 14.0)
            ripples = _smooth_noise(rng, distance.shape, 4.0)
            glint = max(strength, 0.4) * np.clip((ripples - 1.8) * 2.0, 0.0, 1.0)
            rows, columns = np.mgrid[v0:v1, u0:u1]
            self._bleeds.append(
                {
                    "pixels": (rows * self.width + columns).ravel(),  # flat pixel indices
                    "distance": distance.astype(np.float32).ravel(),  # over the bleed radius
                    "glint": (glint.ravel()[None] * self.colour_gain[:, None]).astype(np.float32),
                    "light": self._light[region].ravel(),
                }
            )

    def _make_noise(self) -> None:
        """Noise banks (signal-dependent std from the base image), split into + and - parts
        so that adding them to uint8 saturates correctly; the black level rides on +."""
        cfg, pad = self.config, _NOISE_PAD
        base = self._base_planes.transpose(1, 2, 0).astype(np.float32)
        sigma = cfg.read_noise + cfg.shot_noise * base
        sigma = cv2.copyMakeBorder(
            sigma, pad // 2, pad - pad // 2, pad // 2, pad - pad // 2, cv2.BORDER_REFLECT
        )
        rng = _rng(self.seed, _STREAM_NOISE)
        noise = np.rint(rng.standard_normal(sigma.shape, dtype=np.float32) * sigma)
        self._noise_plus = np.clip(noise + cfg.black_level, 0, 255).astype(np.uint8)
        self._noise_minus = np.clip(-noise, 0, 255).astype(np.uint8)
        self._has_noise = cfg.read_noise > 0.0 or cfg.shot_noise > 0.0

    # -- per frame -------------------------------------------------------------------------

    def render(self, state: SpecimenState, X_R_tip, time_s: float) -> Frame:
        """The frame at ``time_s`` of the specimen in ``state`` with the drill tip at
        ``X_R_tip`` (RigidTransform or 4 x 4; +z of the tip frame out of the tip).

        The specimen layer (base, groove, its completion and annotation) is cached and
        redrawn only on the grid columns whose removed depth or (ruptured) membrane
        changed since the last call, so the result never depends on the call history."""
        sp = self.specimen
        rng = np.random.default_rng(
            [self.seed & 0x7FFFFFFF, 104723, int(round(abs(float(time_s)) * 1e6))]
        )
        removed = sp.removed_depth_map(state)
        membrane = sp.membrane_depth_map(state) if sp.membrane_ruptured(state) else None
        self._update_specimen_layer(removed, membrane)
        planes = self._layer_planes.copy()
        completion_image = self._layer_completion.copy()
        if self._bleeds and np.any(state.bleeding_active):
            self._paint_bleeds(planes, state, completion_image)
        if self._dust_pixel.size:
            self._paint_dust(planes, state, rng)
        drill_mask, drill_pixels = self._paint_drill(planes, removed, pose_matrix(X_R_tip))
        rgb = self._finish(planes, rng)
        annotation = self._layer_annotation.copy()
        if drill_pixels is not None:
            for channel in range(3):
                annotation[channel][drill_pixels] = DRILL_COLOUR[channel]
        annotation = cv2.merge([annotation[0], annotation[1], annotation[2]])
        return Frame(time_s, rgb, completion_image, drill_mask, annotation)

    def _update_specimen_layer(self, removed: np.ndarray, membrane: np.ndarray | None) -> None:
        """Redraws the grid columns that changed since the cached state (all at first)."""
        if self._cached_removed is None:
            self._layer_planes = self._base_planes.copy()
            self._layer_completion = np.zeros((self.height, self.width), np.float32)
            self._layer_annotation = np.zeros((3, self.height, self.width), np.uint8)
            changed = np.any(removed > 0.0, axis=0)
        else:
            changed = np.any(removed != self._cached_removed, axis=0)
        previous = self._cached_membrane
        if (membrane is None) != (previous is None):
            changed |= np.any((membrane if membrane is not None else previous) > 0.0, axis=0)
        elif membrane is not None:
            changed |= np.any(membrane != previous, axis=0)
        self._cached_removed = removed.copy()
        self._cached_membrane = None if membrane is None else membrane.copy()
        if not changed.any():
            return
        # The shading uses the angular gradient: redraw one more column on either side.
        changed = changed | np.roll(changed, 1) | np.roll(changed, -1)
        for first, last in _column_runs(changed):
            self._paint_groove(removed, membrane, first, last)

    def _paint_groove(self, removed, membrane, first: int, last: int) -> None:
        """Cut colour, relief shading and glints of grid columns ``first..last - 1`` into
        the specimen layer (its image, completion and annotation)."""
        sp, look = self.specimen, self.appearance
        n_angular = sp.n_angular
        columns = np.arange(first - 1, last + 1) % n_angular  # one more each side
        depth_window = removed[:, columns]
        inner = slice(1, columns.size - 1)
        ratio = depth_window[:, inner] / self._vertical_thickness[:, first:last]
        completion = np.minimum(ratio, 1.0)
        completion[completion >= _THROUGH] = 1.0
        depth = depth_window.astype(np.float32)
        d_radial = np.gradient(depth[:, inner], float(sp.radial_step), axis=0)
        d_angle = depth[:, 2:] - depth[:, :-2]
        d_angle *= self._inv_r * np.float32(0.5 / sp.angle_step)
        relief = np.float32(look.relief_strength)
        cos, sin = self._cos[:, first:last], self._sin[:, first:last]
        block = (slice(None), slice(first, last))
        slope_x = self._g0x[block] - relief * (cos * d_radial - sin * d_angle)
        slope_y = self._g0y[block] - relief * (sin * d_radial + cos * d_angle)
        inverse_norm = 1.0 / np.sqrt(slope_x * slope_x + slope_y * slope_y + 1.0)
        lx, ly, lz = self._light32
        lambert = np.maximum((lz - slope_x * lx - slope_y * ly) * inverse_norm, 0.0)
        shade = (self.ambient + self._diffuse_scale * lambert) * (1.0 / self._level_shading)
        shade *= self._inv_shade0[block]
        hx, hy, hz = (component[block] for component in self._half)
        n_dot_h = (hz - slope_x * hx - slope_y * hy) * inverse_norm
        glint = np.exp(-self._glint_sharpness * (1.0 - np.minimum(n_dot_h, 1.0)))
        glint -= self._spec0[block]
        np.maximum(glint, 0.0, out=glint)
        glint *= self._glint_strength
        features = [completion.astype(np.float32), shade, glint]
        if membrane is not None:
            rupture = sp.material.membrane_rupture_depth
            features.append((membrane[block] / rupture).astype(np.float32))
        grid = np.stack(features)
        up = np.empty((grid.shape[0], 2 * grid.shape[1] - 1, grid.shape[2]), np.float32)
        up[:, 0::2] = grid
        up[:, 1::2] = grid[:, :-1]
        up[:, 1::2] += grid[:, 1:]
        up[:, 1::2] *= 0.5
        start, stop = self._column_start[first], self._column_start[last]
        if stop <= start:
            return
        width = last - first
        cells = self._ring_row[start:stop] * width + (self._ring_column[start:stop] - first)
        up = up.reshape(up.shape[0], -1)
        c = up[0].take(cells)
        shade_k = up[1].take(cells)
        glint_k = up[2].take(cells)
        index = (c * 255.0 + 0.5).astype(np.intp)
        weight = self._ramp_weight.take(index)
        weight *= self._ring_grain[start:stop]
        colour = self._ring_lit[:, start:stop] * (1.0 - weight)
        weight *= self._ring_light[start:stop]
        for channel in range(3):
            colour[channel] += self._ramp_colour[channel].take(index) * weight
        if membrane is not None:
            torn = np.clip(up[3].take(cells) - 1.0, 0.0, 1.0) * 0.9
            target = self._torn_counts[:, None] * self._ring_light[start:stop]
            colour += torn * (target - colour)
        colour *= shade_k
        glare = self._ring_glare[start:stop] * (1.0 - np.minimum(c * 5.0, 1.0))
        glare += glint_k * self._ring_glint[start:stop]
        colour += self.colour_gain[:, None] * glare
        values = cv2.convertScaleAbs(colour)
        pixels = self._ring_pixel[start:stop]
        quarter = completion_quarter(c)
        for channel in range(3):
            self._layer_planes[channel].reshape(-1)[pixels] = values[channel]
            self._layer_annotation[channel].reshape(-1)[pixels] = QUARTER_COLOURS[:, channel].take(
                quarter
            )
        self._layer_completion.reshape(-1)[pixels] = c

    def _paint_bleeds(self, planes, state: SpecimenState, completion_image) -> None:
        """Blood round the active bleeding sites, pooling in the groove, clotting darker."""
        cfg = self.config
        fresh = np.asarray(cfg.blood_colour, np.float32) * self.colour_gain
        clotted = np.asarray(cfg.clotted_blood_colour, np.float32) * self.colour_gain
        completion = completion_image.reshape(-1)
        for site, bleed in enumerate(self._bleeds):
            if bleed is None or site >= state.bleeding_active.size:
                continue
            if not state.bleeding_active[site]:
                continue
            age = max(float(state.elapsed - state.bleeding_start[site]), 0.0)
            spread = min(1.0, 0.25 + 0.75 * age / cfg.bleeding_spread_s)
            cover = (spread - bleed["distance"]) * (1.0 / 0.08)
            inside = np.flatnonzero(cover > 0.0)
            cover = np.minimum(cover[inside], 1.0)
            pixels = bleed["pixels"][inside]
            alpha = cfg.blood_opacity * cover * (0.7 + 0.3 * completion[pixels])
            clot = min(age / cfg.blood_clot_s, 1.0)
            blood = (1.0 - clot) * fresh + clot * clotted
            light = bleed["light"][inside]
            glint = bleed["glint"][:, inside] * cover
            for channel in range(3):
                flat = planes[channel].reshape(-1)
                value = flat[pixels].astype(np.float32)
                value += alpha * (blood[channel] * light + glint[channel] - value)
                flat[pixels] = cv2.convertScaleAbs(value).ravel()

    def _paint_dust(self, planes, state: SpecimenState, rng: np.random.Generator) -> None:
        """Powder released where the groove passed; a random subset shows in each frame."""
        c_points = self.specimen.completion_at_points(state)
        released = c_points[self._dust_point] >= self._dust_threshold
        if not released.any():
            return
        showing = released & (rng.random(released.size) < self.appearance.dust_persistence)
        selected = showing[self._dust_id]
        pixels = self._dust_pixel[selected]
        alpha = self._dust_alpha[selected]
        target = self._dust_target[:, selected]
        for channel in range(3):
            flat = planes[channel].reshape(-1)
            value = flat[pixels].astype(np.float32)
            value += alpha * (target[channel] - value)
            flat[pixels] = cv2.convertScaleAbs(value).ravel()

    def _drill_points(self, centre: np.ndarray, up: np.ndarray) -> np.ndarray:
        """Points whose hull bounds the drill (ball extremes, both shaft end circles)."""
        cfg, a = self.config, self.specimen.burr_radius
        helper = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        side = helper - (helper @ up) * up
        side /= np.sqrt(side @ side)
        other = np.array(
            [
                up[1] * side[2] - up[2] * side[1],
                up[2] * side[0] - up[0] * side[2],
                up[0] * side[1] - up[1] * side[0],
            ]
        )
        circle = _CIRCLE_COS[:, None] * side + _CIRCLE_SIN[:, None] * other
        ball = centre + a * np.concatenate([_AXES6, circle, 0.7 * (circle - up)])
        bottom = centre + cfg.shaft_radius * circle
        return np.concatenate([ball, bottom, bottom + cfg.shaft_length * up])

    def _paint_drill(self, planes, removed, X_R_tip: np.ndarray):
        """Ray casts the drill (and its shadow) into ``planes``; returns the drill mask and
        its pixels as (rows, columns) (None: not in view)."""
        cfg, sp = self.config, self.specimen
        mask = np.zeros((self.height, self.width), bool)
        axis = X_R_tip[:3, 2] / np.linalg.norm(X_R_tip[:3, 2])
        a = sp.burr_radius
        centre = X_R_tip[:3, 3] - a * axis
        up = -axis
        points = self._drill_points(centre, up)
        if np.any((points - self.p_RC) @ self.R_RC[:, 2] <= 1e-4):
            return mask, None  # the drill reaches behind the camera: not drawn
        self._paint_shadow(planes, points, centre)
        pixels = self.project_points(points)
        u0, v0 = np.floor(pixels.min(axis=0)).astype(int) - 2
        u1, v1 = np.ceil(pixels.max(axis=0)).astype(int) + 3
        u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, self.width), min(v1, self.height)
        if u1 <= u0 or v1 <= v0:
            return mask, None
        # Cast only the rays inside the (dilated) hull of the drill's projected points.
        hull = cv2.convexHull(np.rint(pixels - [u0, v0]).astype(np.int32))
        candidates = np.zeros((v1 - v0, u1 - u0), np.uint8)
        cv2.fillConvexPoly(candidates, hull, 1)
        candidates = cv2.dilate(candidates, np.ones((5, 5), np.uint8))
        rows, columns = np.nonzero(candidates)
        rows_full, columns_full = rows + v0, columns + u0
        rays = self._rays[rows_full, columns_full]
        t, part = _ray_drill_hits(
            self.p_RC, rays, centre, up, a, cfg.shaft_radius, cfg.shaft_length
        )
        hit = np.isfinite(t)
        # The shell hides the ball where it sits below the groove's walls.
        hit_z = self.p_RC[2] + np.where(hit, t, 0.0) * rays[:, 2]
        cell = self._cell_of_pixel[rows_full, columns_full]
        on_ring = cell >= 0
        row_up, column = np.divmod(np.where(on_ring, cell, 0), sp.n_angular)
        depth = 0.5 * (removed[row_up // 2, column] + removed[(row_up + 1) // 2, column])
        surface = self._surface_z[rows_full, columns_full] - np.where(on_ring, depth, 0.0)
        visible = np.flatnonzero(hit & (hit_z >= surface - 1e-7))
        if visible.size == 0:
            return mask, None
        rays, t, part = rays[visible], t[visible], part[visible]
        rows_full, columns_full = rows_full[visible], columns_full[visible]
        normal = _drill_normals(
            self.p_RC + t[:, None] * rays, part, centre, up, a, cfg.shaft_radius
        )
        light = self.light_direction
        half = light - rays
        half /= np.sqrt(np.einsum("ij,ij->i", half, half))[:, None]
        lambert = np.maximum(normal @ light, 0.0)
        specular = np.maximum(np.einsum("ij,ij->i", normal, half), 0.0) ** cfg.drill_shininess
        albedo = np.where(
            (part == 0)[:, None], np.asarray(cfg.burr_colour), np.asarray(cfg.shaft_colour)
        )
        colour = albedo * (self.ambient + self._diffuse_scale * lambert)[:, None]
        colour += cfg.drill_specular * specular[:, None]
        colour *= self._illumination[rows_full, columns_full][:, None] * self.colour_gain
        values = np.clip(colour + 0.5, 0.0, 255.0).astype(np.uint8)
        for channel in range(3):
            planes[channel][rows_full, columns_full] = values[:, channel]
        mask[rows_full, columns_full] = True
        return mask, (rows_full, columns_full)

    def _paint_shadow(self, planes, points: np.ndarray, centre: np.ndarray) -> None:
        """Darkens the drill's shadow, cast along the key light onto the surface's plane."""
        strength = self.config.shadow_strength
        light = self.light_direction
        if strength <= 0.0 or light[2] <= 0.05:
            return
        ground = float(self.specimen.surface_height(np.array(centre[0]), np.array(centre[1])))
        if not np.isfinite(ground):
            return
        cast = points - ((points[:, 2] - ground) / light[2])[:, None] * light
        pixels = self.project_points(cast)
        pad = 4
        u0, v0 = np.floor(pixels.min(axis=0)).astype(int) - pad
        u1, v1 = np.ceil(pixels.max(axis=0)).astype(int) + pad + 1
        u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, self.width), min(v1, self.height)
        if u1 <= u0 or v1 <= v0:
            return
        shadow = np.zeros((v1 - v0, u1 - u0), np.uint8)
        hull = cv2.convexHull(np.rint(pixels - [u0, v0]).astype(np.int32))
        cv2.fillConvexPoly(shadow, hull, 255, cv2.LINE_AA)
        shadow = cv2.blur(shadow, (5, 5))
        rows = np.flatnonzero(shadow.any(axis=1))
        if rows.size == 0:
            return
        band = slice(int(rows[0]), int(rows[-1]) + 1)
        # Integer blend over the band: value * (256 - strength * shadow) / 256.
        factor = 256 - ((strength * 256.0 / 255.0) * shadow[band]).astype(np.uint16)
        patch = planes[:, v0 + band.start : v0 + band.stop, u0:u1]
        patch[...] = (patch * factor + 128) >> 8

    def _finish(self, planes, rng: np.random.Generator) -> np.ndarray:
        """Interleave; optics blur, sensor noise with black level, exposure flicker."""
        cfg = self.config
        rgb = cv2.merge([planes[0], planes[1], planes[2]])
        if cfg.blur_sigma_px > 0.0:
            size = 2 * max(int(2.0 * cfg.blur_sigma_px), 1) + 1  # +-2 sigma (sigma < 1: 3 x 3)
            rgb = cv2.GaussianBlur(rgb, (size, size), cfg.blur_sigma_px)
        oy, ox = (int(k) for k in rng.integers(0, _NOISE_PAD + 1, 2))
        window = (slice(oy, oy + self.height), slice(ox, ox + self.width))
        rgb = cv2.add(rgb, self._noise_plus[window])
        if self._has_noise:
            rgb = cv2.subtract(rgb, self._noise_minus[window])
        if cfg.exposure_flicker > 0.0:
            flicker = 1.0 + cfg.exposure_flicker * float(rng.standard_normal())
            rgb = cv2.convertScaleAbs(rgb, alpha=flicker)
        return rgb


def _column_runs(changed: np.ndarray) -> list[tuple[int, int]]:
    """Runs [first, last) of True in a periodic boolean sequence, split at its end."""
    if changed.all():
        return [(0, int(changed.size))]
    padded = np.concatenate([[False], changed, [False]]).astype(np.int8)
    edges = np.flatnonzero(np.diff(padded))
    return [(int(a), int(b)) for a, b in zip(edges[0::2], edges[1::2], strict=True)]


def _defocus(albedo: np.ndarray, glare: np.ndarray, sigma: np.ndarray):
    """Blends blurred copies of the static scene by the per-pixel defocus ``sigma``, px."""
    top = float(np.max(sigma))
    if top <= 0.05:
        return albedo, glare
    levels = [s for s in _DEFOCUS_LEVELS if s < top] + [min(top, _DEFOCUS_LEVELS[-1])]
    levels = sorted(set(levels))
    stack = np.concatenate([albedo, glare[..., None]], -1)
    position = np.interp(sigma, levels, np.arange(len(levels))).astype(np.float32)
    result = np.zeros_like(stack)
    for index, level in enumerate(levels):
        weight = np.maximum(1.0 - np.abs(position - index), 0.0)
        if not weight.any():
            continue
        image = stack if level <= 0.0 else cv2.GaussianBlur(stack, (0, 0), level)
        result += weight[..., None] * image
    return result[..., :3], result[..., 3]


class Camera(LeafSystem):
    """The simulated microscope: specimen state and drill pose in, image and truth out.

    .. pydrake_system::

        name: camera
        input_ports:
        - tip_pose
        - specimen_state
        output_ports:
        - rgb_image
        - completion_map
        - drill_mask
        - annotation

    - ``tip_pose`` (abstract ``RigidTransform`` X_R_tip): the drill-tip frame in F_R
      (origin at the burr tip, +z along the bit out of the tip).
    - ``specimen_state`` (abstract ``SpecimenState``): the specimen's material state
      (ground truth; world blocks only).
    - ``rgb_image`` (abstract (H, W, 3) uint8 ndarray): the camera image, RGB.
    - ``completion_map`` (abstract (H, W) float32 ndarray): ground-truth completion in
      [0, 1] of the surface point each pixel sees (0 off the annulus).
    - ``drill_mask`` (abstract (H, W) bool ndarray): pixels showing the bit or shaft.
    - ``annotation`` (abstract (H, W, 3) uint8 ndarray): the 6-class RGB annotation.

    A periodic unrestricted update at ``config.rate_hz`` (first at t = 0) renders a
    ``Frame`` into the abstract state; the outputs copy (share) its read-only arrays.
    Before the first update the outputs are black / zero.
    """

    def __init__(self, model: CameraModel):
        super().__init__()
        self.set_name("camera")
        self.model = model
        self.frames_rendered = 0  # render count (tests, benchmarks)
        self.render_seconds: list[float] = []  # wall time of each render (benchmark)
        self._tip_pose = self.DeclareAbstractInputPort(
            "tip_pose", AbstractValue.Make(RigidTransform())
        )
        self._specimen_state = self.DeclareAbstractInputPort(
            "specimen_state", AbstractValue.Make(model.specimen.initial_state())
        )
        blank = Frame.blank(model.width, model.height)
        self._frame_index = self.DeclareAbstractState(AbstractValue.Make(blank))
        self.DeclarePeriodicUnrestrictedUpdateEvent(1.0 / model.config.rate_hz, 0.0, self._update)
        from_state = {self.abstract_state_ticket(self._frame_index)}
        for name, field in (
            ("rgb_image", "rgb"),
            ("completion_map", "completion"),
            ("drill_mask", "drill_mask"),
            ("annotation", "annotation"),
        ):
            example = getattr(blank, field)
            self.DeclareAbstractOutputPort(
                name,
                lambda example=example: AbstractValue.Make(example),
                lambda context, output, field=field: output.set_value(
                    getattr(self.frame(context), field)
                ),
                from_state,
            )

    def frame(self, context: Context) -> Frame:
        """The last rendered ``Frame`` in this system's context."""
        return context.get_abstract_state(self._frame_index).get_value()

    def _update(self, context: Context, state: State) -> EventStatus:
        specimen_state, X_R_tip = self._specimen_state.Eval(context), self._tip_pose.Eval(context)
        start = time.perf_counter()
        frame = self.model.render(specimen_state, X_R_tip, context.get_time())
        self.render_seconds.append(time.perf_counter() - start)
        state.get_mutable_abstract_state(self._frame_index).set_value(frame)
        self.frames_rendered += 1
        return EventStatus.Succeeded()
