"""Online plane fitting (paper Sec. "Plane fitting"): offsets o_z for the z planner.

The paper fits the least-squares plane through the trajectory points whose completion
level is not 0 and moves the other points onto it, so that on a tilted surface the
points that have not met the shell yet cross the empty space at once instead of at v_z.

The exact rule implemented here (``plane_offsets``):

1. touched = c_i > 0 (the paper's c_i != 0; completion is never negative).
2. If fewer than ``min_points`` points are touched, or the touched points span an arc
   (``touched_arc``: 2*pi minus the largest angular gap between consecutive touched
   points) shorter than ``min_arc`` rad, there is no plane and o_z = 0 for every point:
   a plane through a short arc is poorly determined and its tilt would throw the far
   side of the circle around.
3. Otherwise fit z = alpha x + beta y + gamma (least squares over the touched points, x, y
   in F_R) and set, for every UNTOUCHED point, o_z,i = min(0, alpha x_i + beta y_i + gamma
   - z_i): an untouched point above the plane moves down onto it, one below stays (moving
   up would give back descent already made, and the plane is only an estimate of where
   the surface is). Touched points get o_z,i = 0: their own completion governs them.

Units: x, y, z and o_z in m (F_R); alpha, beta dimensionless slopes; gamma in m.
"""

from collections.abc import Sequence

import numpy as np
from pydrake.systems.framework import BasicVector, Context, LeafSystem

from craniodrill.systems.spline import circle_points_xy

TWO_PI = 2.0 * np.pi

Plane = tuple[float, float, float]  # (alpha, beta, gamma): z = alpha x + beta y + gamma


def fit_plane(
    xy: np.ndarray,
    z: np.ndarray,
    touched: np.ndarray,
    center: Sequence[float] | None = None,
) -> Plane | None:
    """Least-squares plane (alpha, beta, gamma) through the touched points, or None.

    ``xy`` (n, 2) m, ``z`` (n,) m, ``touched`` (n,) bool. The fit runs on coordinates
    relative to ``center`` (default: the mean of all ``xy``, the circle centre for the
    evenly spaced points) scaled by their spread, for conditioning; the coefficients are
    reported in F_R. None when fewer than 3 touched points or they are collinear.
    """
    xy = np.asarray(xy, dtype=float)
    z = np.asarray(z, dtype=float)
    touched = np.asarray(touched, dtype=bool)
    if np.count_nonzero(touched) < 3:
        return None
    reference = np.mean(xy, axis=0) if center is None else np.asarray(center, dtype=float)
    relative = xy[touched] - reference
    scale = float(np.sqrt(np.mean(np.sum(relative**2, axis=1))))
    if scale == 0.0:
        return None
    design = np.column_stack([relative / scale, np.ones(len(relative))])
    solution, _, rank, _ = np.linalg.lstsq(design, z[touched], rcond=None)
    if rank < 3:
        return None
    alpha, beta = solution[:2] / scale
    gamma = solution[2] - alpha * reference[0] - beta * reference[1]
    return float(alpha), float(beta), float(gamma)


def touched_arc(phi: np.ndarray, touched: np.ndarray) -> float:
    """The arc (rad) the touched points span: 2*pi minus the largest angular gap between
    consecutive touched points (the wrap gap included); 0 if fewer than 2 are touched."""
    angles = np.sort(np.mod(np.asarray(phi, dtype=float)[np.asarray(touched, dtype=bool)], TWO_PI))
    if angles.size < 2:
        return 0.0
    gaps = np.append(np.diff(angles), angles[0] + TWO_PI - angles[-1])
    return float(TWO_PI - np.max(gaps))


def plane_offsets(
    xy: np.ndarray,
    z: np.ndarray,
    c: np.ndarray,
    min_points: int,
    min_arc: float,
    center: Sequence[float] | None = None,
) -> tuple[np.ndarray, Plane | None]:
    """The offsets o_z (n,) m and the plane (or None) by the rule in the module docstring.

    ``xy`` (n, 2) m, ``z`` (n,) m, ``c`` (n,) completion; ``center`` (m) defaults to the
    mean of ``xy``. Non-finite c_i count as untouched.
    """
    xy = np.asarray(xy, dtype=float)
    z = np.asarray(z, dtype=float)
    touched = np.nan_to_num(np.asarray(c, dtype=float), nan=0.0) > 0.0
    offsets = np.zeros(len(z))
    if np.count_nonzero(touched) < max(int(min_points), 1):
        return offsets, None
    reference = np.mean(xy, axis=0) if center is None else np.asarray(center, dtype=float)
    phi = np.arctan2(xy[:, 1] - reference[1], xy[:, 0] - reference[0])
    if touched_arc(phi, touched) < min_arc:
        return offsets, None
    plane = fit_plane(xy, z, touched, reference)
    if plane is None:
        return offsets, None
    alpha, beta, gamma = plane
    on_plane = alpha * xy[:, 0] + beta * xy[:, 1] + gamma
    untouched = ~touched
    offsets[untouched] = np.minimum(0.0, on_plane[untouched] - z[untouched])
    return offsets, plane


class PlaneFit(LeafSystem):
    """Online plane fitting: completion and point heights -> offsets o_z and the plane.

    .. pydrake_system::

        name: plane_fit
        input_ports:
        - c
        - z_points
        output_ports:
        - o_z
        - plane

    - ``c`` (n, dimensionless in [0, 1]): drilling completion level per point.
    - ``z_points`` (n, m): heights of the trajectory points in F_R (from ``z_planner``).
    - ``o_z`` (n, m): offsets for eq. zp (``plane_offsets``).
    - ``plane`` (3): alpha, beta (dimensionless slopes), gamma (m) of
      z = alpha x + beta y + gamma in F_R; NaN when there is no plane.

    Direct feedthrough on purpose: both outputs are computed from the current inputs in
    the output calc (a 3-parameter least squares over n points, cheap), not kept in
    periodic state. ``z_planner``'s periodic update pulls ``o_z`` computed from the very
    ``z_points`` it is about to update. A periodic copy would hand it the offset computed
    from the previous step's heights; that offset has already been applied once, so it
    would be applied twice and the untouched points would overshoot below the plane and
    oscillate. ``z_planner``'s output depends on its state only, so there is no loop.

    With ``enabled=False`` (the ablation switch) ``o_z`` is all zeros and ``plane`` all
    NaN; the ports stay the same so the diagram does not change.
    """

    def __init__(
        self,
        center: Sequence[float],
        diameter: float,
        n: int,
        min_points: int,
        min_arc: float,
        enabled: bool = True,
    ):
        super().__init__()
        self._center = np.asarray(center, dtype=float)
        self._xy = circle_points_xy(center, diameter, n)
        self._min_points = int(min_points)
        self._min_arc = float(min_arc)
        self._enabled = bool(enabled)
        self._c = self.DeclareVectorInputPort("c", n)
        self._z_points = self.DeclareVectorInputPort("z_points", n)
        self.DeclareVectorOutputPort("o_z", n, self._calc_offsets)
        self.DeclareVectorOutputPort("plane", 3, self._calc_plane)

    def _fit(self, context: Context) -> tuple[np.ndarray, Plane | None]:
        return plane_offsets(
            self._xy,
            self._z_points.Eval(context),
            self._c.Eval(context),
            self._min_points,
            self._min_arc,
            self._center,
        )

    def _calc_offsets(self, context: Context, output: BasicVector) -> None:
        if not self._enabled:
            output.SetFromVector(np.zeros(output.size()))
            return
        output.SetFromVector(self._fit(context)[0])

    def _calc_plane(self, context: Context, output: BasicVector) -> None:
        plane = self._fit(context)[1] if self._enabled else None
        output.SetFromVector(np.full(3, np.nan) if plane is None else np.asarray(plane))
