"""The simulated specimen (egg or mouse skull): shell geometry, removal, force, truth.

Geometry (F_R, z up, SI). The outer surface is an ellipsoid cap: principal radii of
curvature ``R`` and ``R * aspect**2`` at its apex (``R = curvature_radius_mm``, aspect
seeded), apex at ``apex_nominal`` plus a small seeded offset, yawed by a seeded angle and
tilted by ``tilt_deg`` about a seeded horizontal axis through the apex, so the surface
heights vary round the circle. The shell's normal thickness ``t(x, y)`` is a seeded smooth
field spanning ``thickness_mm`` over the annulus (mouse: plus a sagittal and sometimes a
coronal suture ridge, thicker and softer). Its inner surface lies ``t / n_z`` below the
outer one (vertical thickness, ``n_z`` the vertical part of the outer normal); the
membrane (egg shell membrane, mouse dura) lies against the inner surface.

Material state lives on a polar grid in an annulus ``r0 +- grid_half_width`` round the
circle (radius ``r0 = d / 2``): ``n * grid_cells_per_point`` angular cells (one cell
centred on every circle point, 1280 cells of 19.6 um for the default 320 points, so the
0.5 mm burr spans ~25 cells) by ``grid_radial_cells`` radial cells (41 over +-0.75 mm:
37.5 um, where the ball's height error at half a cell off its centre line is 0.7 um; the
middle row lies exactly on the circle). Per cell the state holds the removed depth
(vertical, m, the remaining top is ``top0 - removed``), the membrane's largest
penetration so far and its abrasion wear (m). Nothing is modelled off the annulus: the
burr meets the untouched outer surface there (force, no removal; timed in the state).

The burr is a ball of radius ``a`` whose centre is ``tip - a * tool_axis``. Per cell under
its footprint the ball's lower surface lies at ``z_ball = z_c - sqrt(a^2 - rho^2)``; the
shell interference is ``delta = top - max(z_ball, bottom)`` where positive.

- Removal has a finite rate: the top moves toward ``max(z_ball, bottom)`` by the first
  order law ``delta (1 - exp(-k dt))`` with ``k = cut_rate * max(s, min_cutting_speed)``,
  ``s`` the contact point's distance from the tool axis over ``a`` (a ball burr's cutting
  speed vanishes on its axis: a vertical plunge cuts slowly and builds interference),
  and capped at ``max_removal_speed * dt``.
- Reaction force on the specimen (Winkler contact): every contact cell pushes with
  pressure ``stiffness * delta`` (shell) or ``membrane_stiffness * e`` (membrane,
  ``e = bottom - z_ball`` at cells cut through; ``membrane_torn_factor`` times that once
  torn) along the ball's outward normal at the contact point, times the cell's area; a
  friction force ``friction * |F|`` along the burr's horizontal motion and a spindle drag
  ``spin_friction * |F|`` along ``spin_direction * axis x motion``. The chip thickness,
  and so the interference and the force, grows with the feed (descent speed).
- Membrane: the largest penetration ``e`` per cell is kept, and a spinning burr that
  touches it wears it at ``membrane_abrasion_rate``; the membrane depth of a cell is
  penetration plus wear. Up to ``membrane_rupture_depth`` it deflects elastically; beyond
  it is ruptured (outcome ``over_drill_model`` when the stop criterion was met).

Specimen variation (all seeded from ``seed``, each part from its own stream): apex
offset, aspect, yaw and tilt axis; the thickness field; a smooth stiffness field
(``stiffness_variation``); mouse only: sutures (ridge ``suture_width``, thicker and
``suture_stiffness_factor`` softer), a wetness in ``moisture_range`` that softens the
bone by ``wet_softening`` (for the camera: ``SpecimenModel.moisture``), and bleeding
sites on the ring (Poisson, ``bleeding_sites_mean``) that start when the completion at
their point passes a seeded onset and then soften the bone within ``bleeding_radius``
(``SpecimenState.bleeding_active`` / ``bleeding_start`` tell the camera where and when).

Calibration (an ideal controller with true c, v_z = -6 um/s, 16 s per turn): the thrust
while cutting is 0.1-0.35 N (egg) and 0.15-0.7 N (mouse), the horizontal force about
as large (front-wall normal, friction, spindle drag); it doubles at twice the feed and
falls to the membrane's few mN once a point is through. A vertical tool on a sloped
shell cuts through on the uphill side of the groove first, so the membrane is touched
(mouse: 15-30 um) before the centre line is through: the mouse is the harder specimen.

Ground truth: completion ``c = removed / vertical thickness`` in [0, 1] per cell (exactly
1 once cut through); at the n circle points, the largest cell completion across the
groove within ``groove_truth_half_width`` of the centre line, since a point is through
once its groove shows the membrane anywhere across it, which is what a camera (and an
annotator) sees, and the patch separates along it. On a level shell that is the centre
line; on a steep skull it is the uphill wall, which a vertical burr breaks first. Only
the oracle, the observer, the camera renderer and the summary may read it; no controller
block.

State in the Context (``Specimen``): one abstract state value, a ``SpecimenState``. Drake
deep-copies abstract state twice per unrestricted update (into the scratch state and
back; measured: two ``__deepcopy__`` calls per event). A plain copy of the three grid
arrays (3 x 41 x 1280 doubles, 1.3 MB) costs about 300 us per update, so the grid is
split into angular blocks with copy-on-write: a copy shares every block and a write
first copies the one or two blocks under the burr (~64 angular cells each); the
``point_completion`` array is shared read only the same way. Copies stay independent
values (a cloned Context never sees a later write); a copy costs ~3 us. A step in the air
needs no array operation: a table of the untouched top's maxima per tile of 16 angular cells
and row range bounds the window (``_tile_range_max``). In contact, one compiled loop
(numba, ``_window_contact``) visits the window's cells once: ~40 numpy calls on a 14 x 25
window cost more in call overhead than in arithmetic. Measured in the default oracle egg
trial (2 shared cores, 2026-12-14): the window step (``_contact``) takes 42 us on average
over the trial's 128 Hz updates (93 us as numpy calls), a whole ``Specimen`` update 85 us
(144 us), Drake's input evaluation and two state copies included.
"""

import dataclasses as dc
import math
from collections.abc import Sequence

import numba
import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import Context, EventStatus, LeafSystem, State


@dc.dataclass
class MaterialConfig:
    """Material constants of one specimen kind (the defaults are the egg's)."""

    stiffness: float = 6.0e11  # shell contact (Winkler) modulus: pressure per interference, N/m^3
    stiffness_variation: float = 0.10  # relative amplitude of the smooth stiffness field, 1
    stiffness_wavelength: list[float] = dc.field(
        default_factory=lambda: [2.0e-3, 8.0e-3]
    )  # wavelength band of the stiffness field, m
    thickness_wavelength: list[float] = dc.field(
        default_factory=lambda: [5.0e-3, 25.0e-3]
    )  # wavelength band of the thickness field, m
    thickness_roughness: float = 0.0  # short-wave thickness noise (porous bone), fraction of range
    cut_rate: float = 200.0  # removal rate constant at full cutting speed (ball equator), 1/s
    min_cutting_speed: float = 0.1  # cutting speed floor on the tool axis, fraction of full, 1
    max_removal_speed: float = 2.0e-3  # cap on the speed at which a cell's top descends, m/s
    friction: float = 0.3  # friction force along the burr's motion per contact force, 1
    spin_friction: float = 0.15  # spindle drag across the motion per contact force, 1
    membrane_thickness: float = 70e-6  # membrane beneath the shell (egg ~70 um; rendering), m
    membrane_stiffness: float = 1.5e10  # membrane Winkler modulus (20x softer than shell), N/m^3
    membrane_torn_factor: float = 0.3  # pressure factor once a membrane cell is ruptured, 1
    membrane_rupture_depth: float = 30e-6  # membrane depth (penetration + wear) that ruptures it, m
    membrane_abrasion_rate: float = 1.0e-6  # wear while the spinning burr touches the membrane, m/s
    # Mouse only (zero: none) ------------------------------------------------------------
    suture_width: float = 0.0  # 1/e half-width of a suture ridge, m (0: no sutures)
    suture_stiffness_factor: float = 1.0  # stiffness factor on a suture (fibrous tissue), 1
    coronal_suture_probability: float = 0.0  # chance that a coronal suture is present, 1
    moisture_range: list[float] = dc.field(
        default_factory=lambda: [0.0, 0.0]
    )  # seeded wetness (0 dry .. 1 wet), 1
    wet_softening: float = 0.0  # stiffness loss at full wetness, fraction, 1
    bleeding_sites_mean: float = 0.0  # expected number of bleeding sites on the ring (Poisson), 1
    bleeding_onset_completion: list[float] = dc.field(
        default_factory=lambda: [0.3, 0.7]
    )  # completion at its site that starts a bleed (seeded in range), 1
    bleeding_radius: float = 0.6e-3  # radius of a bleed, m
    bleeding_stiffness_factor: float = 0.7  # stiffness (and friction) factor under a bleed, 1


def _mouse_material() -> MaterialConfig:
    return MaterialConfig(
        stiffness=8.0e11,
        stiffness_variation=0.25,
        stiffness_wavelength=[0.5e-3, 3.0e-3],
        thickness_wavelength=[2.0e-3, 8.0e-3],
        thickness_roughness=0.03,
        cut_rate=150.0,
        max_removal_speed=1.5e-3,
        friction=0.35,
        spin_friction=0.2,
        membrane_thickness=20e-6,
        membrane_stiffness=1.5e10,
        membrane_torn_factor=0.3,
        membrane_rupture_depth=40e-6,
        membrane_abrasion_rate=1.5e-6,
        suture_width=0.6e-3,
        suture_stiffness_factor=0.6,
        coronal_suture_probability=0.5,
        moisture_range=[0.0, 1.0],
        wet_softening=0.25,
        bleeding_sites_mean=1.0,
    )


@dc.dataclass
class SpecimenConfig:
    kind: str = "egg"  # egg | mouse
    seed: int = 0  # seeds every random draw of the specimen
    tilt_deg: float = 8.0  # tilt of the surface cap with respect to F_R, deg
    thickness_mm: list[float] = dc.field(default_factory=lambda: [0.30, 0.38])  # shell range, mm
    curvature_radius_mm: float = 25.0  # radius of curvature of the surface cap (<= 0: flat), mm
    aspect_range: list[float] = dc.field(
        default_factory=lambda: [1.0, 1.2]
    )  # seeded semi-axis ratio of the ellipsoid cap (second radius R*aspect^2), 1
    apex_offset_xy: float = 0.3e-3  # largest seeded horizontal offset of the apex, m
    apex_offset_z: float = 0.2e-3  # largest seeded vertical offset of the apex, m
    max_surface_slope_deg: float = 60.0  # steeper surface over the annulus is an error, deg
    # Rate of the material/force update (``Specimen``), Hz: 128 Hz = every plant step and
    # every force sample (no extra event times); the burr moves 12.3 um a step, under a
    # cell.
    update_hz: float = 128.0
    burr_radius: float = 0.25e-3  # radius a of the ball burr, m
    spindle_direction: float = 1.0  # +1: the burr spins about +z of the tip frame; -1: back, 1
    grid_cells_per_point: int = 4  # angular grid cells per circle point, 1
    grid_radial_cells: int = 41  # radial grid cells (odd: the middle row is the circle), 1
    grid_half_width: float = 0.75e-3  # half-width of the grid annulus (3 a), m
    initial_gap: list[float] = dc.field(
        default_factory=lambda: [0.1e-3, 0.5e-3]
    )  # seeded start height of the tip above the highest surface point, m
    # Half-width of the groove cross-section over which a circle point's ground-truth
    # completion is taken (the largest cell there), m: ~0.6 a, where on a steep skull the
    # uphill wall of the groove breaks through first.
    groove_truth_half_width: float = 0.15e-3
    # Outcome thresholds (judge_outcome) ----------------------------------------------------
    success_cut_level: float = 0.8  # a ring point counts as cut at this completion, 1
    success_fraction: float = 0.75  # cut points needed for the patch to come out, fraction
    bridge_level: float = 0.5  # ring points below this completion form bridges, 1
    max_bridge_arc: float = 1.0e-3  # longest bridge (arc length) that still breaks by hand, m
    egg: MaterialConfig = dc.field(default_factory=MaterialConfig)  # egg material
    mouse: MaterialConfig = dc.field(default_factory=_mouse_material)  # mouse material


OUTCOMES = ("success", "under_drill", "over_drill_model", "over_drill_intervened", "timeout")
STOP_REASONS = ("criterion", "observer", "timeout", "supervisor")

# Component ids of the seeded streams (independent draws per component).
_STREAM_GEOMETRY, _STREAM_THICKNESS, _STREAM_STIFFNESS, _STREAM_MOUSE, _STREAM_GAP = range(5)
_STREAM_BLEEDING = 5


def _rng(seed: int, stream: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), 104729, stream]))


def material_of(config: SpecimenConfig) -> MaterialConfig:
    """The material constants of ``config.kind``."""
    if config.kind == "egg":
        return config.egg
    if config.kind == "mouse":
        return config.mouse
    raise ValueError(f"specimen.kind: unknown kind '{config.kind}' (choose from egg, mouse)")


def initial_gap(config: SpecimenConfig) -> float:
    """Seeded start gap of the tip above the highest surface point on the circle, m."""
    low, high = config.initial_gap
    return float(_rng(config.seed, _STREAM_GAP).uniform(low, high))


def rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix about the unit ``axis`` by ``angle`` rad (Rodrigues)."""
    x, y, z = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    skew = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + np.sin(angle) * skew + (1.0 - np.cos(angle)) * skew @ skew


@dc.dataclass
class EllipsoidCap:
    """Upper surface of an ellipsoid with body frame ``R_WB`` and body centre ``center``."""

    center: np.ndarray  # (3,) ellipsoid centre in F_R, m
    R_WB: np.ndarray  # (3, 3) body axes in F_R
    semi_axes: np.ndarray  # (3,) semi-axes along the body axes, m

    def height_and_normal(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Surface height z (m) over (x, y) and the unit outward normal (..., 3).

        NaN height where the vertical line misses the ellipsoid.
        """
        x, y = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
        inverse_squares = 1.0 / self.semi_axes**2
        offset = np.stack([x - self.center[0], y - self.center[1], -self.center[2] + 0 * x], -1)
        q0 = offset @ self.R_WB  # body coordinates of (x, y, 0)
        r = self.R_WB[2, :]  # body coordinates of F_R's z axis
        qa = np.sum(r * r * inverse_squares)
        qb = 2.0 * np.sum(q0 * r * inverse_squares, axis=-1)
        qc = np.sum(q0 * q0 * inverse_squares, axis=-1) - 1.0
        discriminant = qb * qb - 4.0 * qa * qc
        with np.errstate(invalid="ignore"):
            z = (-qb + np.sqrt(discriminant)) / (2.0 * qa)
        q = q0 + z[..., None] * r
        normal = (q * inverse_squares) @ self.R_WB.T
        normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
        return z, normal


@dc.dataclass
class PlaneSurface:
    """A flat outer surface through ``point`` with unit upward ``normal`` (the limit of an
    infinite curvature radius; ``curvature_radius_mm <= 0``)."""

    point: np.ndarray  # (3,) a point of the plane in F_R, m
    normal: np.ndarray  # (3,) unit normal, up

    def height_and_normal(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x, y = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
        nx, ny, nz = self.normal
        z = self.point[2] - (nx * (x - self.point[0]) + ny * (y - self.point[1])) / nz
        return z, np.broadcast_to(self.normal, z.shape + (3,)).copy()


def make_surface(
    config: SpecimenConfig, apex_nominal: Sequence[float]
) -> EllipsoidCap | PlaneSurface:
    """The seeded outer surface: offset apex, aspect, yaw and tilt (module docstring).

    ``curvature_radius_mm <= 0`` gives a tilted plane through the apex (tests, benchmarks).
    """
    rng = _rng(config.seed, _STREAM_GEOMETRY)
    radius = config.curvature_radius_mm * 1e-3
    aspect = rng.uniform(*config.aspect_range)
    yaw = rng.uniform(-np.pi, np.pi)
    tilt_axis_angle = rng.uniform(-np.pi, np.pi)
    offset_radius = config.apex_offset_xy * np.sqrt(rng.uniform())
    offset_angle = rng.uniform(-np.pi, np.pi)
    offset_z = rng.uniform(-config.apex_offset_z, config.apex_offset_z)
    apex = np.asarray(apex_nominal, dtype=float) + np.array(
        [offset_radius * np.cos(offset_angle), offset_radius * np.sin(offset_angle), offset_z]
    )
    tilt_axis = np.array([np.cos(tilt_axis_angle), np.sin(tilt_axis_angle), 0.0])
    R_WB = rotation_about(tilt_axis, np.radians(config.tilt_deg)) @ rotation_about(
        np.array([0.0, 0.0, 1.0]), yaw
    )
    if radius <= 0.0:
        return PlaneSurface(point=apex, normal=R_WB[:, 2].copy())
    semi_axes = np.array([radius, radius * aspect, radius])
    return EllipsoidCap(center=apex - R_WB[:, 2] * radius, R_WB=R_WB, semi_axes=semi_axes)


def smooth_field(
    rng: np.random.Generator, x: np.ndarray, y: np.ndarray, wavelengths: Sequence[float], modes: int
) -> np.ndarray:
    """A seeded smooth random field (sum of plane waves), zero mean, unit RMS amplitude."""
    low, high = wavelengths
    field = np.zeros_like(x, dtype=float)
    for _ in range(modes):
        wavelength = np.exp(rng.uniform(np.log(low), np.log(high)))
        direction = rng.uniform(-np.pi, np.pi)
        k = 2.0 * np.pi / wavelength
        phase = rng.uniform(-np.pi, np.pi)
        field += np.cos(k * (np.cos(direction) * x + np.sin(direction) * y) + phase)
    return field * np.sqrt(2.0 / modes)


def _normalised(field: np.ndarray) -> np.ndarray:
    span = float(np.max(field) - np.min(field))
    return (field - np.min(field)) / span if span > 0.0 else np.zeros_like(field)


def _tile_range_max(heights: np.ndarray, tile_cells: int) -> np.ndarray:
    """``bound[t, i, j]``: the largest of ``heights`` (rows, columns) over rows i..j (i <= j)
    and the columns of tile t (``tile_cells`` wide), so that a window's highest cell is
    bounded by a few table look-ups."""
    rows, columns = heights.shape
    tiles = -(-columns // tile_cells)
    padded = np.full((rows, tiles * tile_cells), -np.inf)
    padded[:, :columns] = heights
    tile_max = padded.reshape(rows, tiles, tile_cells).max(axis=2).T  # (tiles, rows)
    bound = np.full((tiles, rows, rows), -np.inf)
    for low in range(rows):
        bound[:, low, low:] = np.maximum.accumulate(tile_max[:, low:], axis=1)
    return bound


class _CowGrid:
    """Per-cell fields in angular blocks, copy-on-write (see the module docstring)."""

    def __init__(self, fields: np.ndarray, block_cells: int):
        n_angular = fields.shape[2]
        count = max(1, n_angular // block_cells)
        self.edges = np.linspace(0, n_angular, count + 1).astype(int)
        self.blocks = [
            fields[:, :, a:b].copy() for a, b in zip(self.edges[:-1], self.edges[1:], strict=True)
        ]
        self._token = object()
        self._owners = [self._token] * count
        self._n_angular = int(n_angular)
        self._edge_list = [int(edge) for edge in self.edges]
        self._block_of = np.repeat(np.arange(count), np.diff(self.edges)).tolist()

    def __deepcopy__(self, memo: dict) -> "_CowGrid":
        twin = _CowGrid.__new__(_CowGrid)
        twin.__dict__ = self.__dict__.copy()
        twin.blocks = self.blocks.copy()
        # Neither copy owns the shared blocks any more: both copy before writing. The
        # owner list stays shared: an entry names the one grid (token) that may write that
        # block in place, and a grid's token changes whenever it is copied.
        self._token = object()
        twin._token = object()
        return twin

    def pieces(self, start: int, width: int) -> list[tuple[int, int, int, int]]:
        """Contiguous (block, offset, window offset, length) runs of angular cells
        ``start .. start + width - 1`` (mod the grid)."""
        edges, block_of = self._edge_list, self._block_of
        runs = []
        done = 0
        while done < width:
            cell = (start + done) % self._n_angular
            block = block_of[cell]
            length = min(width - done, edges[block + 1] - cell)
            runs.append((block, cell - edges[block], done, length))
            done += length
        return runs

    def read(self, rows: slice, runs: list[tuple[int, int, int, int]]) -> np.ndarray:
        if len(runs) == 1:
            block, offset, _, length = runs[0]
            return self.blocks[block][:, rows, offset : offset + length].copy()
        parts = [self.blocks[b][:, rows, o : o + n] for b, o, _, n in runs]
        return np.concatenate(parts, axis=2)

    def write(self, rows: slice, runs: list[tuple[int, int, int, int]], values: np.ndarray):
        for block, offset, start, length in runs:
            if self._owners[block] is not self._token:
                self.blocks[block] = self.blocks[block].copy()
                self._owners[block] = self._token
            self.blocks[block][:, rows, offset : offset + length] = values[
                :, :, start : start + length
            ]

    def full(self, field: int | None = None) -> np.ndarray:
        """All fields (3, rows, n_angular), or the one ``field`` (rows, n_angular)."""
        if field is None:
            return np.concatenate(self.blocks, axis=2)
        return np.concatenate([block[field] for block in self.blocks], axis=1)


# The compiled loops are cached in systems/__pycache__ (*.nbi, *.nbc) under this module's
# name: importing this file under another name (by path) leaves entries that the package
# cannot load (numba issue 7075); deleting those files clears it. error_model="numpy":
# division by zero gives inf or nan, as in numpy, instead of raising.
@numba.njit(cache=True, nogil=True, error_model="numpy")
def _window_contact(  # noqa: PLR0913 (the window's numbers, passed flat for the compiled loop)
    constants: np.ndarray,
    row_low: int,
    start: int,
    fields: np.ndarray,
    bleeding: np.ndarray,
    center: tuple[float, float, float],
    a: float,
    axis: tuple[float, float, float],
    vertical_tool: bool,
    cut_exponent: float,
    min_radial: float,
    max_cut: float,
    wear_step: float,
    rupture_depth: float,
    torn_factor: float,
    membrane_stiffness: float,
) -> tuple:
    """The contact of the ball (centre ``center``, radius ``a``) with one window of cells:
    ``fields`` (3, rows, width) are the window's removed depth, membrane penetration and
    wear (updated in place), ``constants`` the model's padded per-cell table from row
    ``row_low`` and column ``start``; ``bleeding`` (rows, width) the stiffness factor, or
    (0, 0) for none. ``cut_exponent`` = -cut_rate dt / a, ``min_radial`` the smallest
    cutting radius (m), ``max_cut`` the largest removal (m), ``wear_step`` the abrasion
    of one step (m).

    Returns (cutting, pressing, removed volume, shell force sums (3), membrane force sums
    (3), membrane contact area, deepest penetration, interference volume, shell contact
    area, largest membrane depth in the window, sum and count of the bleeding factor
    under the ball). Force sums are of (dx, dy, h) times the cell loads; times
    (1, 1, -1) / a they are the forces along the ball's outward normals.
    """
    cx, cy, cz = center
    ax, ay, az = axis
    a2 = a * a
    min_radial2 = min_radial * min_radial
    rows, width = fields.shape[1], fields.shape[2]
    has_bleeding = bleeding.shape[0] > 0
    cutting = pressing = False
    removed_volume = interference = shell_area = membrane_area = 0.0
    penetration = depth_max = bleed_sum = 0.0
    bleed_count = 0
    sx = sy = sz = mx = my = mz = 0.0
    for i in range(rows):
        r = row_low + i
        for j in range(width):
            c = start + j
            dx = constants[0, r, c] - cx
            dy = constants[1, r, c] - cy
            rho2 = dx * dx + dy * dy
            h2 = a2 - rho2
            if h2 <= 0.0:  # outside the ball's footprint: the fields stay as they are
                continue
            h = math.sqrt(h2)  # the ball's half-chord over the cell, m
            ball_bottom = cz - h
            bottom = constants[4, r, c]
            area = constants[6, r, c]
            removed = fields[0, i, j]
            delta = constants[3, r, c] - removed - max(ball_bottom, bottom)
            stiffness = constants[5, r, c]
            if has_bleeding:
                stiffness *= bleeding[i, j]
                bleed_sum += bleeding[i, j]
                bleed_count += 1
            if delta > 0.0:
                cutting = True
                # Cutting speed ~ distance of the contact point from the tool axis.
                if vertical_tool:
                    radial2 = rho2
                else:
                    along = ax * dx + ay * dy - az * h
                    radial2 = a2 - along * along
                cut = math.expm1(math.sqrt(max(radial2, min_radial2)) * cut_exponent) * delta
                cut = max(cut, -max_cut)  # minus the cut, m
                removed -= cut
                fields[0, i, j] = removed
                removed_volume -= cut * area
                load = min(delta, h + h) * area
                interference += load
                shell_area += area
                weight = stiffness * load
                sx += dx * weight
                sy += dy * weight
                sz += h * weight
            # The membrane only shows where a cell is cut through.
            e = bottom - ball_bottom
            if removed >= constants[7, r, c] and e > 0.0:
                pressing = True
                fields[1, i, j] = max(fields[1, i, j], e)
                fields[2, i, j] += wear_step
                penetration = max(penetration, e)
                membrane_area += area
                depth = fields[1, i, j] + fields[2, i, j]
                factor = torn_factor if depth > rupture_depth else 1.0
                weight = membrane_stiffness * e * factor * area
                mx += dx * weight
                my += dy * weight
                mz += h * weight
    if pressing:  # the window's largest membrane depth (cells outside the ball included)
        for i in range(rows):
            for j in range(width):
                depth_max = max(depth_max, fields[1, i, j] + fields[2, i, j])
    return (cutting, pressing, removed_volume, sx, sy, sz, mx, my, mz, membrane_area,
            penetration, interference, shell_area, depth_max, bleed_sum, bleed_count)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _raise_point_completion(
    point_completion: np.ndarray,
    removed: np.ndarray,
    thickness: np.ndarray,
    low: int,
    high: int,
    column0: int,
    per_point: int,
    point: int,
) -> None:
    """Raises ``point_completion`` (n,) in place to the groove's completion in a window:
    window columns ``column0, column0 + per_point, ...`` are circle points ``point, point +
    1, ...`` (mod n); their completion is the largest ``removed / thickness`` over the
    groove's window rows ``low..high``, 1 from ``_THROUGH`` on (``_completion`` is monotone
    in the ratio, and below ``_THROUGH`` < 1 it needs no clipping)."""
    n = point_completion.shape[0]
    index = point
    for j in range(column0, removed.shape[1], per_point):
        completion = removed[low, j] / thickness[low, j]
        for i in range(low + 1, high + 1):
            completion = max(completion, removed[i, j] / thickness[i, j])
        if completion >= _THROUGH:
            completion = 1.0
        index %= n
        if completion > point_completion[index]:
            point_completion[index] = completion
        index += 1


FIELD_REMOVED, FIELD_PENETRATION, FIELD_WEAR = range(3)


@dc.dataclass
class Contact:
    """What one ``SpecimenModel.step`` found (forces on the specimen, F_R)."""

    force: np.ndarray  # (3,) total reaction force on the specimen, N
    shell_force: np.ndarray  # (3,) normal force from shell contact, N
    membrane_force: np.ndarray  # (3,) normal force from membrane contact, N
    interference_volume: float  # shell volume inside the ball, m^3
    shell_contact_area: float  # horizontal area of shell contact, m^2
    membrane_contact_area: float  # horizontal area of membrane contact, m^2
    membrane_penetration: float  # deepest burr penetration below the shell bottom now, m
    removed_volume: float  # shell removed in this step, m^3
    off_grid: bool  # the ball touched the surface off the modelled annulus


_THROUGH = 1.0 - 1e-9  # completion that counts as cut through (rounding of summed cuts)
_ZERO3 = np.zeros(3)
_ZERO3.flags.writeable = False
_NO_SUMMARY = (0.0, 0.0, 0.0, 0.0)  # contact summary of a step without contact
_NO_BLEEDING = np.zeros((0, 0))  # ``_window_contact``'s bleeding factor where none bleeds
_TILE_CELLS = 16  # angular cells per tile of the air test's height bound (``_top_bound``)


def _no_contact() -> Contact:
    return Contact(_ZERO3, _ZERO3, _ZERO3, 0.0, 0.0, 0.0, 0.0, 0.0, False)


class SpecimenState:
    """The specimen's changing state (what the Context holds).

    Copies share what they have not written since: the grid's blocks and the
    ``point_completion`` array (read only once shared; replace it rather than write it)."""

    def __init__(self, grid: _CowGrid, n_points: int, n_bleeds: int):
        self.grid = grid
        # Ground-truth completion at the circle points: the largest over the groove's
        # cross-section (``groove_truth_half_width``), in [0, 1].
        self.point_completion = np.zeros(n_points)
        self.previous_center: tuple[float, float, float] | None = None  # last ball centre, m
        self.elapsed = 0.0  # time stepped so far, s
        self.max_membrane_depth = 0.0  # largest membrane depth (penetration + wear), m
        self.force = _ZERO3  # reaction force of the last step (never written in place), N
        # Last step: interference volume m^3, shell and membrane contact area m^2, e m.
        self.contact_summary = (0.0, 0.0, 0.0, 0.0)
        self.removed_volume = 0.0  # total shell removed, m^3
        self.off_grid_contact_time = 0.0  # time the ball touched the surface off the grid, s
        self.bleeding_active = np.zeros(n_bleeds, dtype=bool)
        self.any_bleeding = False
        self.bleeding_start = np.full(n_bleeds, np.nan)  # elapsed time a bleed began, s

    def __deepcopy__(self, memo: dict) -> "SpecimenState":
        # Runs twice per Drake update: kept lean (no copy-module machinery).
        twin = SpecimenState.__new__(SpecimenState)
        twin.__dict__ = self.__dict__.copy()
        twin.grid = self.grid.__deepcopy__(memo)
        if self.point_completion.flags.writeable:  # shared from now on: the writer copies
            self.point_completion.setflags(write=False)
        if self.bleeding_active.size:  # no sites (egg): the empty arrays are safely shared
            twin.bleeding_active = self.bleeding_active.copy()
            twin.bleeding_start = self.bleeding_start.copy()
        return twin


class SpecimenModel:
    """The specimen's math (numpy only): geometry, material state, removal, force, truth.

    ``apex_nominal`` (3,) m; ``center`` (2,) circle centre (x0, y0) in F_R, m; ``diameter``
    of the circle, m; ``n`` circle points at phi_i = -pi + 2 pi i / n. The model holds a
    state of its own (``self.state``); every state-reading method also takes another
    ``SpecimenState`` (the LeafSystem passes the Context's).
    """

    def __init__(
        self,
        config: SpecimenConfig,
        apex_nominal: Sequence[float] = (0.0, 0.0, 0.100),
        center: Sequence[float] = (0.0, 0.0),
        diameter: float = 0.008,
        n: int = 320,
    ):
        self.config = config
        self.material = material_of(config)
        self.center = np.asarray(center, dtype=float)
        self.circle_radius = 0.5 * float(diameter)
        self.n = int(n)
        self.burr_radius = float(config.burr_radius)
        if config.grid_radial_cells < 3 or config.grid_radial_cells % 2 == 0:
            raise ValueError("specimen.grid_radial_cells: must be odd and at least 3")
        self.surface = make_surface(config, apex_nominal)
        self._make_grid()
        self._make_thickness_and_stiffness()
        self._make_bleeding_sites()
        self._pad = int(np.ceil(self._half_width_cells())) * 2 + 3
        self._groove_rows = int(round(config.groove_truth_half_width / self.radial_step))
        constants = np.stack(
            [
                self.grid_x,
                self.grid_y,
                np.zeros_like(self.top0),  # room for the ball's half-chord h in the window
                self.top0,
                self.bottom,
                self.stiffness,
                self.cell_area,
                self.vertical_thickness * _THROUGH,  # removed depth that counts as cut through
                self.vertical_thickness,
            ]
        )
        # Padded by ``_pad`` columns (periodic): a window is one slice, never two.
        self._constants = np.concatenate([constants, constants[:, :, : self._pad]], axis=2)
        self._top_bound = _tile_range_max(self._constants[3], _TILE_CELLS)
        self.spin_direction = float(np.sign(config.spindle_direction) or 1.0)
        self._center_x, self._center_y = (float(v) for v in self.center)
        self._inner_radius = float(self.radii[0])
        self._inverse_radius = 1.0 / self.burr_radius
        self._groove_low = self.middle_row - self._groove_rows
        self._groove_high = self.middle_row + self._groove_rows
        self.state = self.initial_state()
        self._warm_up()

    def _warm_up(self) -> None:
        """Compiles (or loads from numba's cache) the contact loops now, on a scratch state:
        at the first contact of a real-time run (the emulator's) a ~1 s compile would stall
        the simulation and make its streams look stale."""
        scratch = self.initial_state()
        x = self._center_x + self.circle_radius
        top = float(self.surface_height(np.array(x), np.array(self._center_y)))
        self._step([x, self._center_y, top - 1e-6], [0.0, 0.0, -1.0], 1e-3, scratch)

    # -- construction ----------------------------------------------------------------------

    def _make_grid(self) -> None:
        config = self.config
        self.n_angular = self.n * int(config.grid_cells_per_point)
        self.n_radial = int(config.grid_radial_cells)
        self.angle_step = 2.0 * np.pi / self.n_angular
        self.angles = -np.pi + self.angle_step * np.arange(self.n_angular)
        half = float(config.grid_half_width)
        if half >= self.circle_radius:
            raise ValueError("specimen.grid_half_width: must be smaller than the circle radius")
        r0 = self.circle_radius
        self.radii = np.linspace(r0 - half, r0 + half, self.n_radial)
        self.radial_step = self.radii[1] - self.radii[0]
        self.middle_row = self.n_radial // 2
        radius, angle = np.meshgrid(self.radii, self.angles, indexing="ij")
        self.grid_x = self.center[0] + radius * np.cos(angle)
        self.grid_y = self.center[1] + radius * np.sin(angle)
        self.cell_area = radius * self.angle_step * self.radial_step
        top, normal = self.surface.height_and_normal(self.grid_x, self.grid_y)
        slope_limit = np.cos(np.radians(config.max_surface_slope_deg))
        if not np.all(np.isfinite(top)) or np.min(normal[..., 2]) < slope_limit:
            raise ValueError(
                f"specimen: curvature_radius_mm={config.curvature_radius_mm} with "
                f"tilt_deg={config.tilt_deg} puts the circle off the surface cap (slope over "
                f"{config.max_surface_slope_deg} deg); use a larger radius or a smaller tilt"
            )
        self.top0 = top
        self.surface_normal_z = normal[..., 2]

    def _make_thickness_and_stiffness(self) -> None:
        config, material = self.config, self.material
        x = self.grid_x - self.center[0]
        y = self.grid_y - self.center[1]
        rng = _rng(config.seed, _STREAM_THICKNESS)
        base = _normalised(smooth_field(rng, x, y, material.thickness_wavelength, 6))
        stiffness_field = 1.0 + material.stiffness_variation * smooth_field(
            _rng(config.seed, _STREAM_STIFFNESS), x, y, material.stiffness_wavelength, 10
        )
        mouse = _rng(config.seed, _STREAM_MOUSE)
        ridge = np.zeros_like(x)
        self.sutures: list[tuple[float, float]] = []  # (direction rad, signed offset m)
        if material.suture_width > 0.0:
            # Sagittal suture: roughly along y through the circle; coronal: across it.
            sagittal = (np.pi / 2 + mouse.uniform(-0.25, 0.25), mouse.uniform(-1e-3, 1e-3))
            self.sutures.append(sagittal)
            if mouse.uniform() < material.coronal_suture_probability:
                self.sutures.append((mouse.uniform(-0.25, 0.25), mouse.uniform(-3e-3, 3e-3)))
            for direction, offset in self.sutures:
                distance = -np.sin(direction) * x + np.cos(direction) * y - offset
                ridge = np.maximum(ridge, np.exp(-((distance / material.suture_width) ** 2)))
        roughness = material.thickness_roughness * smooth_field(rng, x, y, [0.5e-3, 1.5e-3], 8)
        low, high = (1e-3 * t for t in config.thickness_mm)
        fraction = _normalised(base + 1.5 * ridge + roughness)
        self.thickness = low + (high - low) * fraction  # normal thickness, m
        self.bottom = self.top0 - self.thickness / self.surface_normal_z
        self.vertical_thickness = self.top0 - self.bottom
        self.moisture = float(mouse.uniform(*material.moisture_range))
        self.suture_ridge = ridge
        self.stiffness = (
            material.stiffness
            * np.clip(stiffness_field, 0.3, None)
            * (1.0 - (1.0 - material.suture_stiffness_factor) * ridge)
            * (1.0 - material.wet_softening * self.moisture)
        )

    def _make_bleeding_sites(self) -> None:
        material = self.material
        rng = _rng(self.config.seed, _STREAM_BLEEDING)
        mean = material.bleeding_sites_mean
        count = int(rng.poisson(mean)) if mean > 0.0 else 0
        self.bleeding_points = rng.integers(0, self.n, count)  # ring point index of each site
        angle = -np.pi + 2.0 * np.pi * self.bleeding_points / self.n
        self.bleeding_xy = self.center + self.circle_radius * np.stack(
            [np.cos(angle), np.sin(angle)], axis=-1
        ).reshape(count, 2)
        self.bleeding_onset = rng.uniform(*material.bleeding_onset_completion, count)

    def _half_width_cells(self) -> float:
        inner = max(self.radii[0] - self.burr_radius, 0.25 * self.circle_radius)
        return self.burr_radius / (inner * self.angle_step)

    def initial_state(self) -> SpecimenState:
        """An untouched specimen."""
        fields = np.zeros((3, self.n_radial, self.n_angular))
        block = max(64, self._pad + 1)
        return SpecimenState(_CowGrid(fields, block), self.n, len(self.bleeding_points))

    # -- geometry queries ------------------------------------------------------------------

    def surface_height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Untouched outer surface height over (x, y) in F_R, m."""
        return self.surface.height_and_normal(x, y)[0]

    def circle_points(self) -> np.ndarray:
        """(n, 2) circle points (x, y) in F_R, m."""
        phi = -np.pi + 2.0 * np.pi * np.arange(self.n) / self.n
        return self.center + self.circle_radius * np.stack([np.cos(phi), np.sin(phi)], -1)

    def point_thickness(self) -> np.ndarray:
        """(n,) vertical shell thickness at the circle points, m."""
        return self.vertical_thickness[self.middle_row, :: self.config.grid_cells_per_point]

    # -- stepping --------------------------------------------------------------------------

    def step(
        self,
        tip_position: Sequence[float],
        tool_axis: Sequence[float],
        dt: float,
        state: SpecimenState | None = None,
    ) -> Contact:
        """Advances the material by ``dt`` s with the burr tip at ``tip_position`` (3, m,
        F_R) and the tip frame's +z axis ``tool_axis`` (3, F_R); returns the contact.

        Writes the state (``self.state`` unless ``state`` is given): removal, membrane,
        completion at the circle points, force and contact summary.
        """
        st = self.state if state is None else state
        tip = np.asarray(tip_position, dtype=float).tolist()
        axis = np.asarray(tool_axis, dtype=float).tolist()
        contact = self._step(tip, axis, dt, st)
        return _no_contact() if contact is None else contact

    def _step(
        self, tip: list[float], tool_axis: list[float], dt: float, st: SpecimenState
    ) -> Contact | None:
        """``step`` on plain floats; None: no contact (the state is written either way)."""
        a = self.burr_radius
        ax, ay, az = tool_axis
        norm = math.sqrt(ax * ax + ay * ay + az * az)
        axis = (ax / norm, ay / norm, az / norm)
        tx, ty, tz = tip
        center = (tx - a * axis[0], ty - a * axis[1], tz - a * axis[2])
        previous = st.previous_center
        if previous is not None and dt > 0.0:
            velocity = (
                (center[0] - previous[0]) / dt,
                (center[1] - previous[1]) / dt,
                (center[2] - previous[2]) / dt,
            )
        else:
            velocity = (0.0, 0.0, 0.0)
        st.previous_center = center
        st.elapsed += dt
        contact = self._contact(center, axis, velocity, dt, st)
        if contact is None:
            st.force = _ZERO3
            st.contact_summary = _NO_SUMMARY
            return None
        st.force = contact.force
        st.contact_summary = (
            contact.interference_volume,
            contact.shell_contact_area,
            contact.membrane_contact_area,
            contact.membrane_penetration,
        )
        st.removed_volume += contact.removed_volume
        return contact

    def _contact(
        self,
        center: tuple[float, float, float],
        axis: tuple[float, float, float],
        velocity: tuple[float, float, float],
        dt: float,
        st: SpecimenState,
    ) -> Contact | None:
        """The window computation of ``step`` (one compiled loop over the window's cells in
        contact, ``_window_contact``; a few table look-ups in the air); None: no contact."""
        a = self.burr_radius
        cx, cy, cz = center
        ux, uy = cx - self._center_x, cy - self._center_y
        rho_c = math.hypot(ux, uy)
        inner, step = self._inner_radius, self.radial_step
        row_low = max(math.ceil((rho_c - a - inner) / step), 0)
        row_high = min(math.floor((rho_c + a - inner) / step), self.n_radial - 1)
        inside_rows = row_low <= row_high and rho_c > a
        if not inside_rows or abs(rho_c - self.circle_radius) > self.config.grid_half_width - a:
            contact = self._off_grid_contact(center, dt, st)
            if not inside_rows or contact is not None:
                return contact
        cell_c = (math.atan2(uy, ux) + math.pi) / self.angle_step
        half = a / (max(rho_c - a, 1e-9) * self.angle_step)
        first = math.ceil(cell_c - half)
        width = min(math.floor(cell_c + half) - first + 1, self._pad, self.n_angular)
        if width <= 0:
            return None
        start = first % self.n_angular
        # In the air: the ball's lowest point (cz - a <= every cell's z_ball) is at or above
        # the untouched top of every window cell, so nothing cuts or presses.
        bottom_z, bound = cz - a, self._top_bound
        for tile in range(start // _TILE_CELLS, (start + width - 1) // _TILE_CELLS + 1):
            if bound[tile, row_low, row_high] > bottom_z:
                break
        else:
            return None
        rows = slice(row_low, row_high + 1)
        runs = st.grid.pieces(start, width)
        fields = st.grid.read(rows, runs)  # a copy: written back below if anything changed
        bleeding = (
            np.ascontiguousarray(self._bleeding_factor(
                self._constants[0, rows, start : start + width],
                self._constants[1, rows, start : start + width], st,
            ))
            if st.any_bleeding else _NO_BLEEDING
        )
        material = self.material
        (cutting, pressing, removed_volume, sx, sy, sz, mx, my, mz, membrane_area,
         penetration, interference, shell_area, depth_max, bleed_sum, bleed_count) = (
            _window_contact(
                self._constants, row_low, start, fields, bleeding, center, a, axis,
                abs(axis[2]) > 0.999999,  # vertical tool: the distance from the axis is horizontal
                -material.cut_rate * dt / a, material.min_cutting_speed * a,
                material.max_removal_speed * dt, material.membrane_abrasion_rate * dt,
                # floats: a YAML integer would make numba compile another variant mid-run
                float(material.membrane_rupture_depth), float(material.membrane_torn_factor),
                float(material.membrane_stiffness),
            )
        )
        if not cutting and not pressing:
            return None
        # (A contact has cells under the ball, so bleed_count > 0 where anything bleeds.)
        friction_factor = bleed_sum / bleed_count if st.any_bleeding else 1.0
        inverse_a = self._inverse_radius
        shell = (sx * inverse_a, sy * inverse_a, sz * -inverse_a)
        membrane = (mx * inverse_a, my * inverse_a, mz * -inverse_a)
        if pressing:
            st.max_membrane_depth = max(st.max_membrane_depth, depth_max)
        normal = [s + m for s, m in zip(shell, membrane, strict=True)]
        friction = self._friction(normal, velocity, axis)
        force = [f + friction_factor * r for f, r in zip(normal, friction, strict=True)]
        st.grid.write(rows, runs, fields)
        if cutting:
            thickness = self._constants[8, rows, start : start + width]
            self._update_points(st, start, row_low, fields[FIELD_REMOVED], thickness)
        return Contact(
            force=np.array(force),
            shell_force=np.array(shell),
            membrane_force=np.array(membrane) if pressing else _ZERO3,
            interference_volume=interference,
            shell_contact_area=shell_area,
            membrane_contact_area=membrane_area,
            membrane_penetration=penetration,
            removed_volume=removed_volume,
            off_grid=False,
        )

    def _friction(
        self,
        normal_force: Sequence[float],
        velocity: tuple[float, float, float],
        axis: tuple[float, float, float],
    ) -> tuple[float, float, float]:
        """Friction along the horizontal motion and spindle drag across it, N."""
        ax, ay, az = axis
        vx, vy, vz = velocity
        along = ax * vx + ay * vy + az * vz
        mx, my, mz = vx - ax * along, vy - ay * along, vz - az * along
        speed = math.sqrt(mx * mx + my * my + mz * mz)
        if speed <= 0.0:
            return (0.0, 0.0, 0.0)
        mx, my, mz = mx / speed, my / speed, mz / speed
        fx, fy, fz = normal_force
        # Full friction above 0.1 mm/s; less when nearly still (no direction to pull in).
        scale = min(speed / 1e-4, 1.0) * math.sqrt(fx * fx + fy * fy + fz * fz)
        mu, spin = self.material.friction, self.material.spin_friction * self.spin_direction
        drag = (ay * mz - az * my, az * mx - ax * mz, ax * my - ay * mx)  # axis x motion
        return (
            scale * (mu * mx + spin * drag[0]),
            scale * (mu * my + spin * drag[1]),
            scale * (mu * mz + spin * drag[2]),
        )

    def _bleeding_factor(self, x: np.ndarray, y: np.ndarray, st: SpecimenState) -> np.ndarray:
        factor = np.ones_like(x)
        radius2 = self.material.bleeding_radius**2
        for site in np.flatnonzero(st.bleeding_active):
            sx, sy = self.bleeding_xy[site]
            wet = (x - sx) ** 2 + (y - sy) ** 2 < radius2
            factor = np.where(wet, self.material.bleeding_stiffness_factor, factor)
        return factor

    def _off_grid_contact(
        self, c: tuple[float, float, float], dt: float, st: SpecimenState
    ) -> Contact | None:
        """Contact with the untouched surface outside the annulus (force, no removal);
        None: no contact."""
        a = self.burr_radius
        surface, normal = self.surface.height_and_normal(np.array(c[0]), np.array(c[1]))
        depth = float(surface) - (c[2] - a)
        if not np.isfinite(depth) or depth <= 0.0:
            return None
        st.off_grid_contact_time += dt
        load = np.pi * a * min(depth, a) ** 2  # interference volume of a ball in a flat face
        force = -self.material.stiffness * load * np.asarray(normal, dtype=float).reshape(3)
        contact = _no_contact()
        contact.force, contact.shell_force = force, force
        contact.interference_volume = load
        contact.shell_contact_area = 2.0 * np.pi * a * min(depth, a)
        contact.off_grid = True
        return contact

    def _update_points(
        self,
        st: SpecimenState,
        start: int,
        row_low: int,
        removed: np.ndarray,
        thickness: np.ndarray,
    ) -> None:
        """Raises the circle points' completion from a window's removed depth and vertical
        thickness (rows from ``row_low``, angular cells from ``start``)."""
        rows, width = removed.shape
        low = max(row_low, self._groove_low) - row_low
        high = min(row_low + rows - 1, self._groove_high) - row_low
        if low > high:
            return
        per_point = self.config.grid_cells_per_point
        column0 = (-start) % per_point  # the window column of the first circle point
        if column0 >= width:
            return
        if not st.point_completion.flags.writeable:  # shared with a copy of the state
            st.point_completion = st.point_completion.copy()
        point = (start + column0) // per_point
        _raise_point_completion(
            st.point_completion, removed, thickness, low, high, column0, per_point, point
        )
        if st.bleeding_active.size:
            starting = ~st.bleeding_active & (
                st.point_completion[self.bleeding_points] >= self.bleeding_onset
            )
            st.bleeding_start[starting] = st.elapsed
            st.bleeding_active |= starting
            st.any_bleeding = bool(st.bleeding_active.any())

    # -- ground truth ----------------------------------------------------------------------

    def completion_at_points(self, state: SpecimenState | None = None) -> np.ndarray:
        """(n,) ground-truth completion c_i in [0, 1] at the circle points: the largest
        cell completion across the groove within ``groove_truth_half_width`` of the centre
        line (a point is through once its groove shows the membrane anywhere across it)."""
        st = self.state if state is None else state
        return st.point_completion.copy()

    def removed_depth_map(self, state: SpecimenState | None = None) -> np.ndarray:
        """(n_radial, n_angular) removed vertical depth per cell, m."""
        st = self.state if state is None else state
        return st.grid.full(FIELD_REMOVED)

    def completion_map(self, state: SpecimenState | None = None) -> np.ndarray:
        """(n_radial, n_angular) completion per cell in [0, 1] (rows: ``radii``, columns:
        ``angles``)."""
        return _completion(self.removed_depth_map(state), self.vertical_thickness)

    def top_height_map(self, state: SpecimenState | None = None) -> np.ndarray:
        """(n_radial, n_angular) remaining shell top height per cell, m (F_R z)."""
        return self.top0 - self.removed_depth_map(state)

    def membrane_depth_map(self, state: SpecimenState | None = None) -> np.ndarray:
        """(n_radial, n_angular) membrane depth (largest penetration + wear) per cell, m."""
        st = self.state if state is None else state
        fields = st.grid.full()
        return fields[FIELD_PENETRATION] + fields[FIELD_WEAR]

    def max_membrane_depth(self, state: SpecimenState | None = None) -> float:
        """Largest membrane depth so far (burr penetration below the shell bottom plus
        abrasion wear), m."""
        st = self.state if state is None else state
        return float(st.max_membrane_depth)

    def membrane_ruptured(self, state: SpecimenState | None = None) -> bool:
        return self.max_membrane_depth(state) > self.material.membrane_rupture_depth

    def deepest_point(self, state: SpecimenState | None = None) -> tuple[np.ndarray, float]:
        """The most complete cell: its (x, y, remaining top z) in F_R (m) and completion."""
        completion = self.completion_map(state)
        row, column = np.unravel_index(int(np.argmax(completion)), completion.shape)
        top = self.top0[row, column] - self.removed_depth_map(state)[row, column]
        point = np.array([self.grid_x[row, column], self.grid_y[row, column], top])
        return point, float(completion[row, column])

    def cut_through_fraction(self, state: SpecimenState | None = None) -> float:
        """Fraction of the circle points with completion >= ``success_cut_level``."""
        completion = self.completion_at_points(state)
        return float(np.mean(completion >= self.config.success_cut_level))

    def longest_bridge_arc(self, state: SpecimenState | None = None) -> float:
        """Longest run of circle points below ``bridge_level`` (periodic), as arc, m."""
        below = self.completion_at_points(state) < self.config.bridge_level
        return longest_periodic_run(below) * 2.0 * np.pi * self.circle_radius / self.n

    def patch_comes_out(self, state: SpecimenState | None = None) -> bool:
        """Enough of the ring cut and no bridge too long to break by hand."""
        return (
            self.cut_through_fraction(state) >= self.config.success_fraction
            and self.longest_bridge_arc(state) <= self.config.max_bridge_arc
        )

    def judge_outcome(self, stopped_by: str, state: SpecimenState | None = None) -> str:
        """The trial's outcome from ground truth at the stop (one of ``OUTCOMES``).

        ``stopped_by``: ``criterion`` (the controller's stop criterion), ``supervisor`` (a
        protective stop: judged like a criterion stop), ``observer`` (the human stopped
        it for significant membrane damage) or ``timeout``.
        """
        if stopped_by not in STOP_REASONS:
            raise ValueError(f"judge_outcome: unknown stop '{stopped_by}' ({STOP_REASONS})")
        if stopped_by == "observer":
            return "over_drill_intervened"
        if stopped_by == "timeout":
            return "timeout"
        if self.membrane_ruptured(state):
            return "over_drill_model"
        return "success" if self.patch_comes_out(state) else "under_drill"

    def summary(self, state: SpecimenState | None = None) -> dict:
        """Ground-truth numbers for the trial summary (SI units)."""
        st = self.state if state is None else state
        completion = self.completion_at_points(st)
        return {
            "cut_through_fraction": self.cut_through_fraction(st),
            "max_membrane_depth": self.max_membrane_depth(st),
            "membrane_ruptured": self.membrane_ruptured(st),
            "longest_bridge_arc": self.longest_bridge_arc(st),
            "completion_mean": float(np.mean(completion)),
            "completion_min": float(np.min(completion)),
            "removed_volume": float(st.removed_volume),
            "off_grid_contact_time": float(st.off_grid_contact_time),
            "bleeding_sites_started": int(np.count_nonzero(st.bleeding_active)),
            "moisture": self.moisture,
        }


def _completion(removed: np.ndarray, thickness: np.ndarray) -> np.ndarray:
    """removed / thickness in [0, 1]; exactly 1 where the shell is cut through (the sum of
    many small cuts misses the thickness by rounding)."""
    completion = np.clip(removed / thickness, 0.0, 1.0)
    completion[completion >= _THROUGH] = 1.0
    return completion


def longest_periodic_run(flags: np.ndarray) -> int:
    """Length of the longest run of True in a periodic boolean sequence."""
    flags = np.asarray(flags, dtype=bool)
    if flags.all():
        return int(flags.size)
    if not flags.any():
        return 0
    rolled = np.roll(flags, -int(np.argmin(flags)))  # start on a False: no wrapped run
    padded = np.concatenate([[False], rolled, [False]]).astype(np.int8)
    edges = np.flatnonzero(np.diff(padded))
    return int(np.max(edges[1::2] - edges[0::2]))


def start_height(model: SpecimenModel) -> float:
    """The highest outer-surface point on the circle, m (F_R z)."""
    phi = -np.pi + 2.0 * np.pi * np.arange(8 * model.n_angular) / (8 * model.n_angular)
    x = model.center[0] + model.circle_radius * np.cos(phi)
    y = model.center[1] + model.circle_radius * np.sin(phi)
    return float(np.max(model.surface_height(x, y)))


_SUCCEEDED = EventStatus.Succeeded()  # the update's (copied) status, made once


class Specimen(LeafSystem):
    """The simulated specimen: the burr's tip pose in, reaction force and truth out.

    .. pydrake_system::

        name: specimen
        input_ports:
        - tip_pose
        output_ports:
        - reaction_force
        - completion_true
        - membrane_depth
        - contact_summary
        - completion_map

    - ``tip_pose`` (abstract ``RigidTransform`` X_R_tip): the drill-tip frame in F_R
      (origin at the burr tip, +z along the bit out of the tip), from ``arm.tool_pose``.
    - ``reaction_force`` (3, N): force ON the specimen in F_R (true: no sensor noise).
    - ``completion_true`` (n, 1): ground-truth c_i at the circle points. Oracle, observer
      and summary only: controller blocks must not read it.
    - ``membrane_depth`` (1, m): largest membrane depth so far (penetration + wear).
    - ``contact_summary`` (4): last update's shell interference volume (m^3), shell and
      membrane contact areas (m^2), deepest current penetration below the shell (m).
    - ``completion_map`` (abstract (n_radial, n_angular) ndarray): completion per grid
      cell (ground truth; world blocks only).
    - ``specimen_state`` (abstract ``SpecimenState``): a copy of the whole state (a cheap
      copy-on-write one), for the simulated camera, which renders it.

    A periodic unrestricted update at ``update_hz`` steps the model with the tip pose
    into the abstract state (a ``SpecimenState``; copy-on-write grid, module docstring).
    The outputs copy from that state.
    """

    def __init__(self, model: SpecimenModel, update_hz: float = 200.0):
        super().__init__()
        self.model = model
        self._period_s = 1.0 / float(update_hz)
        self._tip_pose = self.DeclareAbstractInputPort(
            "tip_pose", AbstractValue.Make(RigidTransform())
        )
        self._state_index = self.DeclareAbstractState(AbstractValue.Make(model.initial_state()))
        self.DeclarePeriodicUnrestrictedUpdateEvent(self._period_s, 0.0, self._update)
        # Outputs depend on the state only: no direct feedthrough from the tip pose.
        from_state = {self.abstract_state_ticket(self._state_index)}
        self.DeclareVectorOutputPort("reaction_force", 3, self._calc_force, from_state)
        self.DeclareVectorOutputPort("completion_true", model.n, self._calc_completion, from_state)
        self.DeclareVectorOutputPort("membrane_depth", 1, self._calc_membrane_depth, from_state)
        self.DeclareVectorOutputPort("contact_summary", 4, self._calc_contact_summary, from_state)
        self.DeclareAbstractOutputPort(
            "completion_map",
            lambda: AbstractValue.Make(np.zeros((model.n_radial, model.n_angular))),
            self._calc_completion_map,
            from_state,
        )
        self.DeclareAbstractOutputPort(
            "specimen_state",
            lambda: AbstractValue.Make(model.initial_state()),
            self._calc_specimen_state,
            from_state,
        )

    def specimen_state(self, context: Context) -> SpecimenState:
        """The ``SpecimenState`` in this system's context (read only)."""
        return context.get_abstract_state(self._state_index).get_value()

    def _update(self, context: Context, state: State) -> EventStatus:
        pose: RigidTransform = self._tip_pose.Eval(context)
        # One matrix as floats: columns 2 and 3 are the tool axis and the tip position.
        (_, _, ax, tx), (_, _, ay, ty), (_, _, az, tz) = pose.GetAsMatrix34().tolist()
        specimen_state = state.get_mutable_abstract_state(self._state_index).get_mutable_value()
        self.model._step([tx, ty, tz], [ax, ay, az], self._period_s, specimen_state)
        return _SUCCEEDED

    def _calc_force(self, context: Context, output) -> None:
        output.SetFromVector(self.specimen_state(context).force)

    def _calc_completion(self, context: Context, output) -> None:
        output.SetFromVector(self.specimen_state(context).point_completion)  # copies

    def _calc_membrane_depth(self, context: Context, output) -> None:
        output.SetAtIndex(0, self.specimen_state(context).max_membrane_depth)

    def _calc_contact_summary(self, context: Context, output) -> None:
        output.SetFromVector(self.specimen_state(context).contact_summary)

    def _calc_completion_map(self, context: Context, output) -> None:
        output.set_value(self.model.completion_map(self.specimen_state(context)))

    def _calc_specimen_state(self, context: Context, output) -> None:
        output.set_value(self.specimen_state(context).__deepcopy__({}))

    def summary(self, context: Context) -> dict:
        """Ground-truth summary numbers from this system's context (SI units)."""
        return self.model.summary(self.specimen_state(context))

    def judge_outcome(self, context: Context, stopped_by: str) -> str:
        """The outcome at the stop from this system's context (``SpecimenModel``)."""
        return self.model.judge_outcome(stopped_by, self.specimen_state(context))
