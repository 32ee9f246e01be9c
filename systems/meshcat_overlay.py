"""What the controller thinks, drawn in Meshcat next to the arm: the groove coloured by
completion, the planned spline and the fitted plane (``--meshcat``).

Drawn under ``/craniodrill/`` in F_R (Drake's world, where ``MeshcatVisualizer`` draws
the arm):

- ``specimen``: the specimen's top surface round the circle, translucent (simulation:
  from the specimen model, once at initialization; on the arm there is none to draw).
- ``groove``: a band the burr's width along the circle at each point's planned height
  (``z_points``), coloured by the controller's completion ``c`` (viridis: 0 dark blue,
  1 yellow).
- ``truth``: a thinner band just outside it coloured by the ground truth (simulation
  only; the controller never reads it).
- ``spline``: one turn of the constrained spline the tip follows (``tip_trajectory``).
- ``plane``: the plane ``plane_fit`` fitted, a translucent square round the circle;
  hidden while there is no plane.

The geometry is plain functions (``groove_mesh``, ``plane_patch``, ``surface_disk``,
``completion_colors``); the LeafSystem only publishes them, at ``rate_hz`` and once more
at the end of a simulation (a forced publish), never in an output calc.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import Meshcat, Rgba, SurfaceTriangle, TriangleSurfaceMesh
from pydrake.systems.framework import EventStatus, LeafSystem

from craniodrill.systems.spline import circle_angles

PREFIX = "/craniodrill"
SPECIMEN_RGBA = Rgba(0.93, 0.87, 0.74, 0.45)
PLANE_RGBA = Rgba(0.3, 0.55, 1.0, 0.3)
SPLINE_RGBA = Rgba(1.0, 0.35, 0.1, 1.0)


def completion_colors(c: np.ndarray) -> np.ndarray:
    """(3, k) RGB in [0, 1] of completions (k,) on matplotlib's viridis map; NaN (no
    estimate) is grey."""
    from matplotlib import colormaps

    c = np.asarray(c, dtype=float)
    rgb = colormaps["viridis"](np.clip(np.nan_to_num(c, nan=0.0), 0.0, 1.0))[:, :3]
    rgb[~np.isfinite(c)] = 0.5
    return np.ascontiguousarray(rgb.T)


def ring_faces(n: int, rings: int) -> np.ndarray:
    """(3, 2 n (rings - 1)) triangles joining ``rings`` closed rings of n vertices each
    (vertex index ring * n + i), periodic in i; counter-clockwise seen from +z when the
    rings go outwards."""
    i = np.arange(n)
    following = (i + 1) % n
    faces = []
    for ring in range(rings - 1):
        inner, outer = ring * n, (ring + 1) * n
        faces.append(np.stack([inner + i, inner + following, outer + following]))
        faces.append(np.stack([inner + i, outer + following, outer + i]))
    return np.ascontiguousarray(np.concatenate(faces, axis=1), dtype=np.int32)


def groove_mesh(center: Sequence[float], radius: float, half_width: float, z: np.ndarray,
                c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertices (3, 3n), faces, colors (3, 3n)) of a band ``radius +- half_width`` along
    the circle: three rings (inner, centre, outer) at each point's height ``z`` (n,),
    coloured by ``c`` (n,). Point i sits at ``circle_angles(n)[i]``."""
    z = np.asarray(z, dtype=float)
    n = len(z)
    phi = circle_angles(n)
    radii = radius + half_width * np.array([-1.0, 0.0, 1.0])
    x = center[0] + radii[:, None] * np.cos(phi)[None, :]
    y = center[1] + radii[:, None] * np.sin(phi)[None, :]
    vertices = np.stack([x.ravel(), y.ravel(), np.tile(z, 3)])
    colors = np.tile(completion_colors(c), (1, 3))
    return np.ascontiguousarray(vertices), ring_faces(n, 3), colors


def plane_patch(plane: np.ndarray, center: Sequence[float], half_size: float
                ) -> TriangleSurfaceMesh | None:
    """A square ``2 half_size`` wide round ``center`` on z = alpha x + beta y + gamma
    (``plane``: alpha, beta, gamma), two triangles; None when the plane is NaN."""
    alpha, beta, gamma = (float(value) for value in plane)
    if not np.all(np.isfinite([alpha, beta, gamma])):
        return None
    x0, y0 = float(center[0]), float(center[1])
    corners = [(x0 + sx * half_size, y0 + sy * half_size)
               for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    vertices = [np.array([x, y, alpha * x + beta * y + gamma]) for x, y in corners]
    return TriangleSurfaceMesh([SurfaceTriangle(0, 1, 2), SurfaceTriangle(0, 2, 3)],
                               vertices)


def surface_disk(surface_height: Callable[[np.ndarray, np.ndarray], np.ndarray],
                 center: Sequence[float], outer_radius: float, rings: int = 16,
                 sectors: int = 96) -> TriangleSurfaceMesh:
    """The surface z = surface_height(x, y) over a disk round ``center``: a centre vertex
    and ``rings`` rings of ``sectors`` vertices."""
    phi = 2.0 * np.pi * np.arange(sectors) / sectors
    radii = outer_radius * np.arange(1, rings + 1) / rings
    x = np.concatenate([[center[0]], (center[0] + radii[:, None] * np.cos(phi)).ravel()])
    y = np.concatenate([[center[1]], (center[1] + radii[:, None] * np.sin(phi)).ravel()])
    z = np.asarray(surface_height(x, y), dtype=float)
    points = [np.array(point) for point in zip(x, y, z, strict=True)]
    triangles = [SurfaceTriangle(0, 1 + i, 1 + (i + 1) % sectors) for i in range(sectors)]
    for a, b, c in ring_faces(sectors, rings).T:
        triangles.append(SurfaceTriangle(int(a) + 1, int(b) + 1, int(c) + 1))
    return TriangleSurfaceMesh(triangles, points)


class MeshcatOverlay(LeafSystem):
    """Publishes the controller's groove, spline and plane to Meshcat.

    .. pydrake_system::

        name: meshcat_overlay
        input_ports:
        - c
        - z_points
        - plane
        - tip_trajectory
        - completion_true (only with show_truth)

    ``c`` (n, in [0, 1]), ``z_points`` (n, m, F_R), ``plane`` (3: alpha, beta, gamma (m);
    NaN for none), ``tip_trajectory`` (abstract ``TipTrajectory``), ``completion_true``
    (n). No outputs. ``surface_height(x, y)`` (m, vectorised), when given, draws the
    specimen once at initialization.
    """

    def __init__(self, meshcat: Meshcat, n: int, center: Sequence[float], diameter: float,
                 burr_radius: float, rate_hz: float = 4.0, show_truth: bool = False,
                 surface_height: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None):
        super().__init__()
        self._meshcat = meshcat
        self._center = (float(center[0]), float(center[1]))
        self._radius = 0.5 * float(diameter)
        self._half_width = float(burr_radius)
        self._surface_height = surface_height
        self._c = self.DeclareVectorInputPort("c", n)
        self._z = self.DeclareVectorInputPort("z_points", n)
        self._plane = self.DeclareVectorInputPort("plane", 3)
        self._trajectory = self.DeclareAbstractInputPort("tip_trajectory",
                                                         AbstractValue.Make(None))
        self._truth = self.DeclareVectorInputPort("completion_true", n) if show_truth else None
        self.DeclarePeriodicPublishEvent(1.0 / rate_hz, 0.0, self._publish)
        self.DeclareForcedPublishEvent(self._publish)
        self.DeclareInitializationPublishEvent(self._initialize)

    def _initialize(self, context) -> EventStatus:
        if self._surface_height is not None:
            disk = surface_disk(self._surface_height, self._center, self._radius + 2e-3)
            self._meshcat.SetObject(f"{PREFIX}/specimen", disk, SPECIMEN_RGBA)
        return self._publish(context)

    def _publish(self, context) -> EventStatus:
        z = self._z.Eval(context)
        vertices, faces, colors = groove_mesh(self._center, self._radius, self._half_width,
                                              z, self._c.Eval(context))
        self._meshcat.SetTriangleColorMesh(f"{PREFIX}/groove", vertices, faces, colors)
        if self._truth is not None:
            # A thin band outside the groove, slightly above it, so both stay visible.
            vertices, faces, colors = groove_mesh(
                self._center, self._radius + 1.6 * self._half_width, 0.3 * self._half_width,
                z + 0.5 * self._half_width, self._truth.Eval(context))
            self._meshcat.SetTriangleColorMesh(f"{PREFIX}/truth", vertices, faces, colors)
        trajectory = self._trajectory.Eval(context)  # a TipTrajectory
        if trajectory is not None:
            phi = np.linspace(-np.pi, np.pi, 361)
            curve = np.stack([self._center[0] + self._radius * np.cos(phi),
                              self._center[1] + self._radius * np.sin(phi),
                              np.asarray(trajectory.spline(phi), dtype=float)])
            self._meshcat.SetLine(f"{PREFIX}/spline", np.ascontiguousarray(curve), 2.0,
                                  SPLINE_RGBA)
        patch = plane_patch(self._plane.Eval(context), self._center, self._radius + 1.5e-3)
        if patch is not None:
            self._meshcat.SetObject(f"{PREFIX}/plane", patch, PLANE_RGBA)
        self._meshcat.SetProperty(f"{PREFIX}/plane", "visible", patch is not None)
        return EventStatus.Succeeded()
