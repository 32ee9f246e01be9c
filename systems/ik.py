"""Constrained model-predictive IK (osqp): the drill-tip trajectory -> joint commands.

Paper Sec. "constrained inverse kinematics" (it cites Marinho 2024). Every IK period
h = 1/rate_hz one quadratic program plans N joint steps ahead, linearised at the plan's
base posture q_0 (normally the previous command):

    q_k = q_0 + delta_k,  dq_k = delta_k - delta_{k-1}  (delta_0 = 0),   k = 1..N
    tip   p_k ~ p_0 + J_p delta_k                                          m
    axis  a_k ~ a_0 + J_a delta_k,   J_a = d(axis)/dq = -[a_0]x J_omega   (unit vector)

  minimise  sum_k  w_track |p_k - target(t_0 + k h)|^2        tracking (the spline's
                                                               future points, known ahead;
                                                               at most k h v_tip away)
                 + w_smooth |V (dq_k - dq_{k-1})|^2            dq_0 = previous increment
                 + w_damp |V dq_k|^2                           V = diag(1 / v_max)
                 + w_posture |N_p (q_k - q_nominal)|^2         N_p = I - J_p^+ J_p
                 + w_axis |B a_k|^2                            tool tilt, kept small
  subject to  n_i . B a_k <= rho                 tool axis within theta_max of d (polygon)
              (q_k - lo) >= (1 - g)(q_{k-1} - lo),  (hi - q_k) >= (1 - g)(hi - q_{k-1})
              |dq_k| <= s v_max h,   |dq_k - dq_{k-1}| <= a_max h^2

B (2x3) spans the plane perpendicular to the drilling axis d, so only the tilt of the
tool axis is constrained and the rotation about it is left free. The cone of half angle
theta_plan = axis_plan_fraction * theta_max is replaced by the inscribed regular polygon
(rho = sin(theta_plan) cos(pi/m)); the rest of theta_max absorbs the linearisation error.
The posture cost acts through N_p, the null space of the tracking task, so it never
trades tip accuracy for posture; the tilt cost can be zeroed within that null space too
(the arm has 8 joints for 5 constrained task directions), so it does not fight tracking
at the optimum either, and it keeps the axis off the polygon. The joint-limit rows are a
velocity damper: each step may close at most the fraction g of the distance to the margin
boundary lo/hi, so a limit is approached exponentially and never crossed (q_k stays in
[lo, hi]). With g <= a_max h / (s v_max) following the damper is always within the
acceleration limit, which keeps the QP feasible from one period to the next. An optional
position box (the Ik system's "stay near the measured joints") tightens lo/hi.

Conditioning decides whether osqp (ADMM) converges in tens or thousands of iterations:
the tracking task is stiff and the null space soft, so the tracking weight is no larger
than accuracy needs (0.1 per um^2 tracks the path to ~10 nm), the joint costs are taken
per unit of each joint's velocity limit (else the slow rail and stage are the "cheapest"
joints and saturate first), the far targets are pulled in to max_tip_speed, and osqp's
own equilibration is off (it stalled some near-limit problems at a small violation).

The decision variables are the offsets delta_k (not the increments dq_k; same problem):
with them the Hessian and the constraint matrix are block banded. osqp is set up once
with a fixed sparsity pattern (every structural entry stored even when it is zero) and
each solve updates P, q, A, l, u in place and warm-starts from the shifted previous plan.
Variables and constraint rows are in units of 1e-4 rad (m for the stage, unit-vector
components for the axis) and the tracking error in microns, so that osqp's tolerances
mean micron-level accuracy. Joint positions are clipped into their bounds after the solve
(osqp meets constraints only to its tolerance). A solve that fails (infeasible, not
converged, non-finite, or constraints violated beyond ``feasibility_tolerance``) returns a
hold: dq = 0 and a status; the command never jumps.

``Ik`` wraps this as a LeafSystem: a periodic discrete update solves and stores the
command segment; ``q_cmd`` is a first-order hold from the previous command to the new one
over one period, so the station's 1 kHz differentiation of ``q_cmd`` sees no staircase.
"""


import dataclasses as dc
import math
import time

import numpy as np
import osqp
from pydrake.common.value import AbstractValue
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import JacobianWrtVariable
from pydrake.systems.framework import BasicVector, Context, DiscreteValues, LeafSystem
from scipy import sparse

from craniodrill.diagrams.workcell import (
    ARM_JOINTS,
    ARM_MODEL,
    NUM_ARM_JOINTS,
    TIP_FRAME,
    JointLimits,
    arm_joint_limits,
)


@dc.dataclass
class IkConfig:
    rate_hz: float = 30.0  # solve rate (the planner's), Hz
    horizon: int = 5  # prediction horizon N (joint increments)
    theta_max_deg: float = 1.0  # tool axis within this angle of the drilling axis, deg
    drilling_axis: list[float] = dc.field(default_factory=lambda: [0.0, 0.0, -1.0])  # d, F_R
    # The QP plans within this fraction of theta_max; the rest covers linearisation.
    axis_plan_fraction: float = 0.9
    axis_polygon_sides: int = 12  # sides of the polygon inscribed in the cone section
    joint_margin_fraction: float = 0.02  # joints stay this fraction of their range inside
    # Velocity damper: at most rate * h of the distance to the margin per period, 1/s.
    joint_limit_approach_rate: float = 5.0
    velocity_scale: float = 0.5  # fraction of the model's joint velocity limits used
    # a_max = acceleration_rate * v_max per joint, 1/s (when acceleration_limits is empty).
    acceleration_rate: float = 5.0
    acceleration_limits: list[float] = dc.field(default_factory=list)  # rad/s^2 | m/s^2, x8
    # Per um^2 of tip error, at each horizon step; larger tracks no better (the path is
    # followed to ~10 nm) but conditions the QP worse.
    tracking_weight: float = 0.1
    # The target of horizon step k is taken at most k h max_tip_speed from the tip
    # (direction kept), so a far target is approached at this speed and the QP stays
    # well scaled (an mm-sized error against the joint limits takes osqp 1000s of
    # iterations); the planned path moves at 1.6 mm/s. m/s.
    max_tip_speed: float = 0.005
    smoothness_weight: float = 1.0e-4  # per urad^2 of change of the increment per period
    damping_weight: float = 1.0e-6  # per urad^2 of joint increment per period
    # Smoothness and damping measure joint j in units of its velocity limit
    # (urad / (v_max_j / (1 rad/s))); false: plain urad | um.
    normalize_joint_costs: bool = True
    posture_weight: float = 1.0e-3  # per mrad^2 of null-space distance to q_nominal
    axis_centering_weight: float = 1.0  # per mrad^2 of tool tilt (|B a_k|)
    # The command stays within this of the measured joints (rad | m); beyond it the plan's
    # base moves towards them, by at most half a period's velocity/acceleration limit.
    command_deviation_tolerance: float = 0.01
    # Targets are taken this much later than the command's time, to cancel a steady servo
    # latency: the simulated station's discrete arm (SAP's implicit PD with the command's
    # velocity fed forward) reaches a command exactly one plant step (1/128 s) later,
    # 12 um along the path; set the real servo's on hardware. s.
    command_lead_s: float = 0.0078125
    # Accepted constraint violation of osqp's answer, rad | m | axis components (joint
    # positions are then clipped exactly): 1e-5 rad per period is 0.03 % of the
    # acceleration limit and 0.0006 deg of tilt.
    feasibility_tolerance: float = 1.0e-5
    osqp_eps_abs: float = 1.0e-4  # osqp absolute tolerance (problem units, see module doc)
    osqp_eps_rel: float = 1.0e-4  # osqp relative tolerance
    osqp_max_iter: int = 1000  # osqp iteration limit per solve
    osqp_check_termination: int = 5  # osqp checks convergence every this many iterations
    # osqp's Ruiz equilibration passes (0 = off: the problem is scaled by hand, see the
    # module doc; with it on, some near-limit problems stall at a small violation).
    osqp_scaling: int = 0


# Problem units: a variable or constraint row of 1.0 is this many rad (or m, or
# unit-vector components); tracking residuals are in microns.
_UNIT = 1.0e-4
_TRACK_UNIT = 1.0e-6
_SMOOTH_UNIT = 1.0e-6
_POSTURE_UNIT = 1.0e-3
_AXIS_UNIT = 1.0e-3
_OSQP_INFINITY = 1.0e30  # osqp's OSQP_INFTY: bounds beyond it mean "none"
_ACCEPTED_STATUS = (
    osqp.SolverStatus.OSQP_SOLVED,
    osqp.SolverStatus.OSQP_SOLVED_INACCURATE,
    osqp.SolverStatus.OSQP_MAX_ITER_REACHED,  # accepted only if the constraints hold
)


@dc.dataclass(frozen=True)
class KinematicsSample:
    """The arm at one posture: drill-tip position and tool axis and their Jacobians."""

    q: np.ndarray  # (8,) rad | m
    tip_position: np.ndarray  # (3,) m, F_R
    axis: np.ndarray  # (3,) unit vector, the drill_tip frame's +z in F_R
    jacobian_tip: np.ndarray  # (3, 8) d tip_position / dq, m/rad | m/m
    jacobian_axis: np.ndarray  # (3, 8) d axis / dq, 1/rad | 1/m
    rotation: np.ndarray  # (3, 3) R_R_tip, the drill_tip frame's orientation in F_R
    jacobian_angular: np.ndarray  # (3, 8) the tip frame's angular velocity / qdot, F_R


@dc.dataclass(frozen=True)
class IkResult:
    """One solve: the planned postures, or a hold that repeats the previous command."""

    solved: bool
    status: str  # "solved", "solved inaccurate", or "hold: <why>"
    q_plan: np.ndarray  # (N, 8) planned commands q_1..q_N, rad | m
    increments: np.ndarray  # (N, 8) dq_1..dq_N (dq_1 from the previous command), rad | m
    predicted_tips: np.ndarray  # (N, 3) linearised tip positions of the plan, m
    iterations: int
    solve_time_s: float  # wall time of assembly + osqp, s


def axis_angle(axis: np.ndarray, drilling_axis: np.ndarray) -> float:
    """Angle between the tool axis and the drilling axis, rad (accurate near zero)."""
    d = np.asarray(drilling_axis, dtype=float) / np.linalg.norm(drilling_axis)
    return _angle_to_unit(np.asarray(axis, dtype=float), d)


def _angle_to_unit(a: np.ndarray, d: np.ndarray) -> float:
    """``axis_angle`` for a unit ``d`` (float64 arrays): the per-update status needs no
    normalisation or conversion (each costs about as much as the formula)."""
    a0, a1, a2 = a.tolist()
    d0, d1, d2 = d.tolist()
    cross = (a1 * d2 - a2 * d1, a2 * d0 - a0 * d2, a0 * d1 - a1 * d0)
    return math.atan2(math.hypot(*cross), float(a @ d))


def perpendicular_basis(direction: np.ndarray) -> np.ndarray:
    """(2, 3) orthonormal rows spanning the plane perpendicular to ``direction``."""
    d = np.asarray(direction, dtype=float) / np.linalg.norm(direction)
    helper = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = helper - np.dot(helper, d) * d
    e1 /= np.linalg.norm(e1)
    return np.vstack([e1, np.cross(d, e1)])


def _inverse_gram(jacobian: np.ndarray) -> tuple[float, ...] | None:
    """The upper triangle (00, 01, 02, 11, 12, 22) of (J J')^-1 for a (3, n) J, or None
    when J is (nearly) rank deficient. Closed form in Python floats: numpy's linalg
    calls cost more than the whole QP update at this size."""
    (a, b, c), (_, d, e), (_, _, f) = (jacobian @ jacobian.T).tolist()
    c00, c01, c02 = d * f - e * e, c * e - b * f, b * e - c * d
    c11, c12, c22 = a * f - c * c, b * c - a * e, a * d - b * b
    determinant = a * c00 + b * c01 + c * c02
    if not determinant > 1e-10 * ((a + d + f) / 3.0) ** 3:
        return None
    return tuple(value / determinant for value in (c00, c01, c02, c11, c12, c22))


def null_space_projector(jacobian: np.ndarray) -> np.ndarray | None:
    """I - J^+ J for a (3, n) J of full row rank: the joint motions that leave J's task
    still. None when J is (nearly) rank deficient."""
    inverse = _inverse_gram(jacobian)
    if inverse is None:
        return None
    g00, g01, g02, g11, g12, g22 = inverse
    gram_inverse = np.array([[g00, g01, g02], [g01, g11, g12], [g02, g12, g22]])
    return np.eye(jacobian.shape[1]) - jacobian.T @ gram_inverse @ jacobian


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _axis_jacobian(axis: np.ndarray, jacobian: np.ndarray) -> np.ndarray:
    """d axis / dq = -[a]x J_omega (d a/dt = omega x a) for the (6, n) spatial Jacobian;
    -[a]x written out (the same matrix product as ``-_skew(axis) @ J_omega``)."""
    a0, a1, a2 = axis.tolist()
    negative_skew = np.array([[-0.0, a2, -a1], [-a2, -0.0, a0], [a1, -a0, -0.0]])
    return negative_skew @ jacobian[:3, :]


def _csc_pattern(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows, columns (CSC order) and indptr of the True entries of ``mask``."""
    rows, cols = np.nonzero(mask)
    order = np.lexsort((rows, cols))
    rows, cols = rows[order], cols[order]
    indptr = np.concatenate([[0], np.cumsum(np.bincount(cols, minlength=mask.shape[1]))])
    return rows, cols, indptr


class _Osqp:
    """osqp, set up once, then updated in place and warm-started on every solve.

    Calls the compiled solver object behind ``osqp.OSQP`` directly when it has the
    expected methods: the Python wrapper's ``update``/``solve`` add about 40 us per solve
    here (a derivative cache and a namespace copy of the info struct), a quarter of the
    budget at N = 1. Falls back to the public API otherwise.
    """

    def __init__(self):
        self.interface = osqp.OSQP()
        self.setups = 0
        self._fast = None

    @property
    def ready(self) -> bool:
        return self.setups > 0

    def setup(self, p: sparse.csc_matrix, q, a: sparse.csc_matrix, lower, upper, **settings):
        self.interface.setup(p, q, a, lower, upper, **settings)
        self.setups += 1
        compiled = getattr(self.interface, "_solver", None)
        needed = ("update_data_vec", "update_data_mat", "warm_start", "solve", "info", "solution")
        self._fast = compiled if all(hasattr(compiled, name) for name in needed) else None

    def solve(self, q, lower, upper, p_values, a_values, x0, y0):
        """Returns (status_val, status text, iterations, primal residual, x, y)."""
        fast = self._fast
        if fast is not None:
            fast.update_data_vec(q=q, l=lower, u=upper)
            fast.update_data_mat(P_x=p_values, P_i=None, A_x=a_values, A_i=None)
            fast.warm_start(x0, y0)
            fast.solve()
            info, solution = fast.info, fast.solution
            # solution.x and .y are fresh arrays on every access (no copy needed).
            return (info.status_val, info.status, info.iter, info.prim_res,
                    solution.x, solution.y)
        self.interface.update(q=q, l=lower, u=upper, Px=p_values, Ax=a_values)
        self.interface.warm_start(x=x0, y=y0)
        result = self.interface.solve(raise_error=False)
        info = result.info
        return (info.status_val, info.status, info.iter, info.prim_res,
                np.array(result.x), np.array(result.y))


class MpcIk:
    """The model-predictive IK QP (numpy + osqp only; see the module docstring).

    Args:
        limits: joint position (lower, upper) and velocity limits in ARM_JOINTS order
            (any object with those three arrays, e.g. ``workcell.JointLimits``).
        config: the IK parameters.
        q_nominal: (8,) the posture the null-space cost pulls towards, rad | m.

    osqp is set up at the first ``solve`` (with that solve's data, so that its initial
    step size and, if enabled, its scaling fit real data) and only updated and
    warm-started afterwards; ``solver`` and ``solver_setups`` expose that.
    """

    def __init__(self, limits: JointLimits, config: IkConfig, q_nominal: np.ndarray):
        n, horizon = NUM_ARM_JOINTS, int(config.horizon)
        if horizon < 1:
            raise ValueError(f"ik.horizon must be >= 1, got {horizon}")
        if config.axis_polygon_sides < 3:
            raise ValueError(f"ik.axis_polygon_sides must be >= 3, got {config.axis_polygon_sides}")
        self.config = config
        self.horizon = horizon
        self.period = 1.0 / config.rate_hz
        h = self.period
        self.q_nominal = np.asarray(q_nominal, dtype=float).copy()
        lower, upper = np.asarray(limits.lower, float), np.asarray(limits.upper, float)
        margin = config.joint_margin_fraction * (upper - lower)
        self.lower, self.upper = lower + margin, upper - margin  # margin boundaries
        v_max = config.velocity_scale * np.asarray(limits.velocity, float)
        if config.acceleration_limits:
            if len(config.acceleration_limits) != n:
                raise ValueError(f"ik.acceleration_limits needs {n} values (one per joint), "
                                 f"got {len(config.acceleration_limits)}")
            a_max = np.asarray(config.acceleration_limits, float)
        else:
            a_max = config.acceleration_rate * np.asarray(limits.velocity, float)
        self.step_limit = v_max * h  # |dq_k|, rad | m per period
        self.joint_metric = (1.0 / np.asarray(limits.velocity, float)) ** 2 if (
            config.normalize_joint_costs) else np.ones(n)
        self.acceleration_step_limit = a_max * h * h  # |dq_k - dq_{k-1}|
        # Damper gain per period, capped so that following it respects a_max.
        self.gain = np.minimum.reduce(
            [np.full(n, config.joint_limit_approach_rate * h), np.ones(n), a_max * h / v_max]
        )
        self.drilling_axis = np.asarray(config.drilling_axis, float)
        self.drilling_axis /= np.linalg.norm(self.drilling_axis)
        self.basis = perpendicular_basis(self.drilling_axis)
        sides = int(config.axis_polygon_sides)
        angles = 2.0 * math.pi * np.arange(sides) / sides
        self.polygon_normals = np.column_stack([np.cos(angles), np.sin(angles)])
        self.theta_plan = math.radians(config.theta_max_deg) * config.axis_plan_fraction
        self.polygon_offset = math.sin(self.theta_plan) * math.cos(math.pi / sides)

        self._sides = sides
        self._rows_per_step = sides + 3 * n
        self._num_variables = n * horizon
        self._num_rows = self._rows_per_step * horizon
        self._build_constant_matrices()
        self.solver = _Osqp()
        self._warm_x = np.zeros(self._num_variables)
        self._warm_y = np.zeros(self._num_rows)

    @property
    def solver_setups(self) -> int:
        """How many times osqp was set up (1 after the first solve, and it stays 1)."""
        return self.solver.setups

    # -- problem structure -------------------------------------------------------------

    def _build_constant_matrices(self) -> None:
        n, horizon, sides, rows_per_step = (
            NUM_ARM_JOINTS, self.horizon, self._sides, self._rows_per_step
        )
        # Second differences of the increments (smoothness) and first differences
        # (damping) as scalar (N x N) operators on delta_1..delta_N.
        second = np.eye(horizon)
        first = np.eye(horizon)
        for k in range(1, horizon):
            second[k, k - 1] = -2.0
            first[k, k - 1] = -1.0
            if k >= 2:
                second[k, k - 2] = 1.0
        self._second_difference_t = second.T.copy()
        c = self.config
        smooth = 2.0 * c.smoothness_weight * (_UNIT / _SMOOTH_UNIT) ** 2
        damp = 2.0 * c.damping_weight * (_UNIT / _SMOOTH_UNIT) ** 2
        # Joint metric of the smoothness and damping costs: each joint's increment in
        # units of its velocity limit (1 rad/s | 1 m/s over v_max), so that the slow rail
        # and stage are not the cheapest joints to move and saturate first.
        metric = self.joint_metric
        p_constant = np.kron(smooth * second.T @ second + damp * first.T @ first, np.diag(metric))
        self._q_smooth = -2.0 * c.smoothness_weight * _UNIT / _SMOOTH_UNIT**2 * metric
        self._q_damp = -2.0 * c.damping_weight * _UNIT / _SMOOTH_UNIT**2 * metric

        # P: dense upper 8x8 blocks on the diagonal (the per-step costs), diagonal
        # entries of the blocks one and two steps off it (smoothness).
        p_mask = np.zeros((self._num_variables, self._num_variables), dtype=bool)
        for k in range(horizon):
            block = slice(n * k, n * (k + 1))
            p_mask[block, block] = np.triu(np.ones((n, n), dtype=bool))
            for lag in (1, 2):
                if k - lag >= 0:
                    p_mask[n * (k - lag) + np.arange(n), n * k + np.arange(n)] = True
        p_rows, p_cols, self._p_indptr = _csc_pattern(p_mask)
        self._p_rows, self._p_cols = p_rows, p_cols
        self._p_constant_values = p_constant[p_rows, p_cols]
        # Each P entry's index in the per-step block (flattened 8x8), or 64 (a zero).
        on_block = p_rows // n == p_cols // n
        self._p_block_map = np.where(on_block, (p_rows % n) * n + p_cols % n, n * n)
        self._block_extended = np.zeros(n * n + 1)

        # A, row groups per step k: axis polygon (sides), damper (8), velocity (8),
        # acceleration (8).
        a_matrix = np.zeros((self._num_rows, self._num_variables))
        a_mask = np.zeros_like(a_matrix, dtype=bool)
        diagonal = np.arange(n)
        for k in range(horizon):
            row = rows_per_step * k
            col = n * k
            a_mask[row : row + sides, col : col + n] = True  # axis polygon (set per solve)
            damper, velocity, accel = (row + sides + j * n + diagonal for j in range(3))
            for rows in (damper, velocity, accel):
                a_matrix[rows, col + diagonal] = 1.0
                a_mask[rows, col + diagonal] = True
            if k >= 1:
                a_matrix[damper, col - n + diagonal] = -(1.0 - self.gain)
                a_matrix[velocity, col - n + diagonal] = -1.0
                a_matrix[accel, col - n + diagonal] = -2.0
                for rows in (damper, velocity, accel):
                    a_mask[rows, col - n + diagonal] = True
            if k >= 2:
                a_matrix[accel, col - 2 * n + diagonal] = 1.0
                a_mask[accel, col - 2 * n + diagonal] = True
        a_rows, a_cols, self._a_indptr = _csc_pattern(a_mask)
        self._a_rows, self._a_cols = a_rows, a_cols
        self._a_values = a_matrix[a_rows, a_cols]
        on_polygon = a_rows % rows_per_step < sides
        self._a_polygon_positions = np.flatnonzero(on_polygon)
        self._a_polygon_map = (a_rows % rows_per_step * n + a_cols % n)[on_polygon]

        # Bounds (lower, upper) x (N, rows_per_step) in units of _UNIT: constant parts.
        self._damper = slice(sides, sides + n)
        self._velocity = slice(sides + n, sides + 2 * n)
        self._accel = slice(sides + 2 * n, sides + 3 * n)
        bounds = np.zeros((2, horizon, rows_per_step))
        bounds[0, :, :sides] = -_OSQP_INFINITY
        bounds[0, :, self._velocity] = -self.step_limit / _UNIT
        bounds[1, :, self._velocity] = self.step_limit / _UNIT
        bounds[0, :, self._accel] = -self.acceleration_step_limit / _UNIT
        bounds[1, :, self._accel] = self.acceleration_step_limit / _UNIT
        self._bounds_constant = bounds
        self._margins = np.vstack([self.lower, self.upper])
        self._damper_clip_low = np.array([[-np.inf], [0.0]])
        self._damper_clip_high = np.array([[0.0], [np.inf]])
        self._gain_in_units = self.gain / _UNIT
        self._normals_in_units = self.polygon_normals / _UNIT
        self._offset_in_units = self.polygon_offset / _UNIT
        # (5, 6): tip rows as they are, axis rows onto the plane perpendicular to d.
        self._task_map = np.zeros((5, 6))
        self._task_map[:3, :3] = np.eye(3)
        self._task_map[3:, 3:] = self.basis

        # Cost scales in problem units.
        self._track_hessian = 2.0 * c.tracking_weight * (_UNIT / _TRACK_UNIT) ** 2
        self._track_gradient = -2.0 * c.tracking_weight * _UNIT / _TRACK_UNIT**2
        self._axis_hessian = 2.0 * c.axis_centering_weight * (_UNIT / _AXIS_UNIT) ** 2
        self._axis_gradient = 2.0 * c.axis_centering_weight * _UNIT / _AXIS_UNIT**2
        self._posture_hessian = 2.0 * c.posture_weight * (_UNIT / _POSTURE_UNIT) ** 2
        self._posture_gradient = 2.0 * c.posture_weight * _UNIT / _POSTURE_UNIT**2
        self._posture_eye = self._posture_hessian * np.eye(n)
        self._task_residual = np.empty((horizon, 5))
        self._tracking_residual = self._task_residual[:, :3]  # a view
        # Work buffers of ``_solve`` (filled in place every solve; osqp copies its data).
        self._stacked_jacobians = np.empty((6, n))  # [J_p; J_a]
        self._task = np.empty((5, n))
        self._weights = np.zeros((5, 5))  # W; the centring entries are constant
        self._weights[3, 3] = self._weights[4, 4] = self._axis_hessian
        self._weighted_task = np.empty((5, n))
        self._p_values = np.empty_like(self._p_constant_values)
        self._gradient = np.empty((horizon, n))
        self._gradient_first, self._q_vector = self._gradient[0], self._gradient.ravel()  # views
        self._hessian_block = self._block_extended[:-1].reshape(n, n)  # a view
        self._bounds = np.empty_like(self._bounds_constant)
        bounds = self._bounds  # views of its parts, made once:
        self._lower, self._upper = bounds[0].ravel(), bounds[1].ravel()
        self._first_accel_bounds = bounds[:, 0, self._accel]  # (2, 8)
        self._polygon_upper_bounds = bounds[1, :, :sides]  # (N, sides)
        self._damper_bounds = bounds[:, :, self._damper]  # (2, N, 8)
        self._box_margins = np.empty_like(self._margins)
        # Row views: the margin boundaries, and those intersected with a position box.
        self._margin_rows = tuple(self._margins)
        self._box_margin_rows = tuple(self._box_margins)
        self._distances = np.empty_like(self._margins)
        self._null_correction = np.empty(3)
        # Dot products with ones test finiteness like a sum does (NaN and inf propagate),
        # for less than ndarray.sum costs at these sizes.
        self._ones_p = np.ones(len(self._p_constant_values))
        self._ones_variables = np.ones(self._num_variables)
        self._ones_polygon = np.ones(sides * n)
        self._ones_rows = np.ones(self._num_rows)
        self._reach = c.max_tip_speed * self.period * np.arange(1, horizon + 1)
        self._reach_squared = self._reach**2
        # A screen in Python floats, a hair below the exact test (numpy sums the squares in
        # another order; at N = 5 einsum and any cost several times the screen).
        self._reach_squared_screen = (self._reach_squared * (1.0 - 1e-9)).tolist()

        # Warm start: the plan re-expressed relative to its own first step (the next
        # base), the last step extrapolated; duals moved up one step, the last repeated.
        shift = np.zeros((horizon, horizon))
        for k in range(horizon - 1):
            shift[k, k + 1], shift[k, 0] = 1.0, -1.0
        shift[-1, -1] += 2.0 if horizon >= 2 else 1.0
        if horizon >= 2:
            shift[-1, -2] -= 1.0
            shift[-1, 0] -= 1.0
        self._warm_shift = np.kron(shift, np.eye(n))
        steps_after = np.minimum(np.arange(horizon) + 1, horizon - 1)
        self._dual_shift = (
            steps_after[:, np.newaxis] * rows_per_step + np.arange(rows_per_step)
        ).ravel()

    def _setup_solver(self, q, lower, upper, p_values, a_values) -> None:
        c = self.config
        p = sparse.csc_matrix((p_values, self._p_rows, self._p_indptr),
                              shape=(self._num_variables, self._num_variables))
        a = sparse.csc_matrix((a_values, self._a_rows, self._a_indptr),
                              shape=(self._num_rows, self._num_variables))
        self.solver.setup(
            p, q, a, lower, upper,
            eps_abs=c.osqp_eps_abs, eps_rel=c.osqp_eps_rel, max_iter=c.osqp_max_iter,
            check_termination=c.osqp_check_termination, polishing=False, warm_starting=True,
            scaling=c.osqp_scaling, verbose=False, eps_prim_inf=1.0e-5, eps_dual_inf=1.0e-5,
        )

    # -- solve ---------------------------------------------------------------------------

    def reset_warm_start(self) -> None:
        self._warm_x[:] = 0.0
        self._warm_y[:] = 0.0

    def hold(self, q_previous: np.ndarray, tip: np.ndarray, why: str,
             iterations: int = 0, started: float | None = None) -> IkResult:
        """The result that keeps the previous command: no motion, never a jump."""
        self.reset_warm_start()
        horizon = self.horizon
        elapsed = 0.0 if started is None else time.perf_counter() - started
        return IkResult(
            solved=False, status=f"hold: {why}",
            q_plan=np.tile(q_previous, (horizon, 1)),
            increments=np.zeros((horizon, NUM_ARM_JOINTS)),
            predicted_tips=np.tile(tip, (horizon, 1)),
            iterations=iterations, solve_time_s=elapsed,
        )

    def solve(
        self,
        sample: KinematicsSample,
        targets: np.ndarray,
        dq_previous: np.ndarray,
        shift: np.ndarray | None = None,
        position_box: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> IkResult:
        """Plans N steps from the base posture ``sample.q``.

        Args:
            sample: the kinematics at the base q_0 (normally the previous command).
            targets: (N, 3) tip targets at t_0 + k h, k = 1..N, m in F_R.
            dq_previous: (8,) the increment applied in the previous period, rad | m.
            shift: (8,) how far the base already is from the previous command (the
                bounded measured-q correction; default none). The first increment
                dq_1 = q_1 - (q_0 - shift) counts it against the velocity and
                acceleration limits.
            position_box: (lower, upper) (8,) each, rad | m: further position bounds,
                intersected with the margin boundaries and approached the same way
                (the Ik system keeps the command near the measured joints with it).
        """
        return self._solve(np.asarray(sample.q, dtype=float), sample.tip_position, sample.axis,
                           sample.jacobian_tip, sample.jacobian_axis, targets, dq_previous,
                           shift, position_box)

    def _solve(self, q0, tip, axis, jacobian_tip, jacobian_axis, targets, dq_previous,
               shift, position_box) -> IkResult:
        """``solve`` on the sample's arrays. Assembles into the preallocated buffers of
        ``_build_constant_matrices`` (osqp copies what it is given), with the same
        arithmetic, operation for operation, as the plain expressions in the comments."""
        started = time.perf_counter()
        horizon = self.horizon
        q_previous = q0 if shift is None else q0 - shift
        inverse_gram = _inverse_gram(jacobian_tip)
        if inverse_gram is None:
            return self.hold(q_previous, tip, "singular tip Jacobian", 0, started)
        # (5, 8): the tip Jacobian and the tilt Jacobian B J_a
        # (task = task_map @ [J_p; J_a]).
        stacked, task = self._stacked_jacobians, self._task
        stacked[:3] = jacobian_tip
        stacked[3:] = jacobian_axis
        np.matmul(self._task_map, stacked, out=task)
        tilt = self.basis @ axis  # (2,)

        # Hessian block of every step: J_p' w_t J_p + w_p (I - J_p' G^-1 J_p) + (B J_a)' w_a
        # (B J_a), written as task' W task + w_p I with G = J_p J_p' folded into W (the
        # constant centring entries of W are set once).
        track, posture = self._track_hessian, self._posture_hessian
        i00, i01, i02, i11, i12, i22 = (posture * value for value in inverse_gram)
        weights = self._weights
        weights[:3, :3] = ((track - i00, -i01, -i02),
                           (-i01, track - i11, -i12),
                           (-i02, -i12, track - i22))
        # block[:-1] = (task' @ (W @ task) + w_p I).ravel(); the last entry stays 0.
        hessian_block = self._hessian_block
        np.matmul(weights, task, out=self._weighted_task)
        np.matmul(task.T, self._weighted_task, out=hessian_block)
        hessian_block += self._posture_eye
        # p_values = P's constant values + block[P's block map]
        p_values = self._p_values
        # (mode "clip": the indices are valid, and "raise" would buffer the output)
        self._block_extended.take(self._p_block_map, out=p_values, mode="clip")
        p_values += self._p_constant_values

        # Linear term (N, 8) = residual (N, 5) @ task + posture, where the posture
        # gradient w_p N_p c = w_p (c - J_p' G^-1 J_p c) puts its J_p part in the residual.
        posture_offset = q0 - self.q_nominal
        j0, j1, j2 = (jacobian_tip @ posture_offset).tolist()
        g00, g01, g02, g11, g12, g22 = inverse_gram
        posture_gradient = self._posture_gradient
        null_correction = self._null_correction
        null_correction[0] = posture_gradient * (g00 * j0 + g01 * j1 + g02 * j2)
        null_correction[1] = posture_gradient * (g01 * j0 + g11 * j1 + g12 * j2)
        null_correction[2] = posture_gradient * (g02 * j0 + g12 * j1 + g22 * j2)
        errors = targets - tip
        screens = zip(errors.tolist(), self._reach_squared_screen, strict=True)
        if any(e0 * e0 + e1 * e1 + e2 * e2 > screen for (e0, e1, e2), screen in screens):
            squared = np.einsum("ij,ij->i", errors, errors)
            if (squared > self._reach_squared).any():
                errors *= np.minimum(1.0, self._reach / np.sqrt(squared))[:, np.newaxis]
        # residual = [track_gradient * errors - null_correction, axis_gradient * tilt]
        np.multiply(errors, self._track_gradient, out=self._tracking_residual)
        self._tracking_residual -= null_correction
        self._task_residual[:, 3:] = self._axis_gradient * tilt
        # gradient = residual @ task + posture_gradient * posture_offset
        gradient = self._gradient
        np.matmul(self._task_residual, task, out=gradient)
        gradient += posture_gradient * posture_offset
        bounds = self._bounds
        bounds[...] = self._bounds_constant
        if shift is None:
            # dq_1 - dq_0 = delta_1 - dq_prev: only the first step sees dq_prev.
            self._gradient_first += self._q_smooth * dq_previous
            self._first_accel_bounds += dq_previous / _UNIT
        else:
            # dq_k - dq_{k-1} = (D delta)_k - b_k with b_1 = dq_prev - shift, b_2 = shift;
            # dq_1 = delta_1 + shift.
            offsets = np.zeros((horizon, NUM_ARM_JOINTS))
            offsets[0] = dq_previous - shift
            if horizon >= 2:
                offsets[1] = shift
            gradient += self._q_smooth * (self._second_difference_t @ offsets)
            gradient[0] -= self._q_damp * shift
            bounds[:, :, self._accel] += offsets / _UNIT
            bounds[:, 0, self._velocity] -= shift / _UNIT

        # Constraint matrix: only the axis-polygon blocks change.
        polygon = self.polygon_normals @ task[3:]  # (sides, 8)
        a_values = self._a_values
        a_values[self._a_polygon_positions] = polygon.take(self._a_polygon_map)

        # Bounds. An axis already outside the polygon may not get worse, a joint already
        # beyond its margin boundary may not go further (both keep the QP feasible).
        polygon_now = self._normals_in_units @ tilt
        np.subtract(np.maximum(self._offset_in_units, polygon_now), polygon_now,
                    out=self._polygon_upper_bounds)
        margins, (lower_margin, upper_margin) = self._margins, self._margin_rows
        if position_box is not None:
            margins = self._box_margins
            box_lower, box_upper = self._box_margin_rows
            np.maximum(lower_margin, position_box[0], out=box_lower)
            np.minimum(upper_margin, position_box[1], out=box_upper)
            lower_margin, upper_margin = box_lower, box_upper
        # distances = gain * min(max(margins - q0, clip_low), clip_high), in units
        distances = self._distances
        np.subtract(margins, q0, out=distances)
        np.maximum(distances, self._damper_clip_low, out=distances)
        np.minimum(distances, self._damper_clip_high, out=distances)
        distances *= self._gain_in_units
        self._damper_bounds[...] = distances[:, np.newaxis, :]

        q_vector, lower, upper = self._q_vector, self._lower, self._upper
        # These sums see every input (NaN and inf propagate; "no bound" is a finite 1e30).
        if not math.isfinite(p_values @ self._ones_p + q_vector @ self._ones_variables
                             + polygon.ravel() @ self._ones_polygon + upper @ self._ones_rows):
            return self.hold(q_previous, tip, "non-finite input", 0, started)

        if not self.solver.ready:
            self._setup_solver(q_vector, lower, upper, p_values, a_values)
        status, status_text, iterations, primal_residual, x, y = self.solver.solve(
            q_vector, lower, upper, p_values, a_values, self._warm_x, self._warm_y
        )
        if status not in _ACCEPTED_STATUS:
            return self.hold(q_previous, tip, status_text, iterations, started)
        if not math.isfinite(x @ self._ones_variables):
            return self.hold(q_previous, tip, "non-finite solution", iterations, started)
        violation = primal_residual * _UNIT  # max |A x - z|, z the projection onto [l, u]
        if not violation <= self.config.feasibility_tolerance:
            return self.hold(q_previous, tip,
                             f"{status_text}, constraints violated by {violation:.2e}",
                             iterations, started)

        # Position limits exactly (osqp meets them to its tolerance, ~1e-8 rad): a joint
        # pushed against its margin boundary for minutes must not creep past it.
        # q_plan = min(max(q0 + UNIT x, min(lower, q0)), max(upper, q0))
        q_plan = _UNIT * x.reshape(horizon, NUM_ARM_JOINTS)
        q_plan += q0
        np.maximum(q_plan, np.minimum(lower_margin, q0), out=q_plan)
        np.minimum(q_plan, np.maximum(upper_margin, q0), out=q_plan)
        offsets = q_plan - q0
        increments = offsets.copy()
        increments[1:] -= offsets[:-1]
        if shift is not None:
            increments[0] += shift
        if horizon >= 2:
            self._warm_x, self._warm_y = self._warm_shift @ x, y[self._dual_shift]
        else:
            self._warm_x, self._warm_y = x, y
        return IkResult(
            solved=True,
            status="solved" if status == osqp.SolverStatus.OSQP_SOLVED else status_text,
            q_plan=q_plan, increments=increments,
            predicted_tips=tip + offsets @ jacobian_tip.T,
            iterations=iterations, solve_time_s=time.perf_counter() - started,
        )


class ArmKinematics:
    """Drill-tip position, tool axis and their Jacobians for arm postures (Drake).

    Keeps one plant context; ``plant`` may be the arm-only plant of
    ``workcell.make_arm_plant()`` or any plant with the ``arm8`` model in it.
    """

    def __init__(self, plant: MultibodyPlant, tip_frame: str = TIP_FRAME):
        self._plant = plant
        self._context = plant.CreateDefaultContext()
        self._instance = plant.GetModelInstanceByName(ARM_MODEL)
        self._tip = plant.GetFrameByName(tip_frame)
        self._world = plant.world_frame()
        columns = np.array(
            [plant.GetJointByName(name, self._instance).velocity_start() for name in ARM_JOINTS]
        )
        # The arm-only plant's velocities are the arm's, in order: the Jacobian's columns
        # need no selection (None) then.
        in_order = (plant.num_velocities() == NUM_ARM_JOINTS
                    and np.array_equal(columns, np.arange(NUM_ARM_JOINTS)))
        self._columns = None if in_order else columns
        self._origin = np.zeros(3)  # the Jacobian's point: the tip frame's origin

    def _pose_and_jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """[R_R_tip | p_R_tip] (3, 4) and the spatial-velocity Jacobian (6, 8) at ``q``."""
        self._plant.SetPositions(self._context, self._instance, q)
        pose = self._tip.CalcPoseInWorld(self._context).GetAsMatrix34()
        jacobian = self._plant.CalcJacobianSpatialVelocity(
            self._context, JacobianWrtVariable.kV, self._tip, self._origin,
            self._world, self._world,
        )
        return pose, jacobian if self._columns is None else jacobian[:, self._columns]

    def _tip_task(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(tip position, tool axis, tip Jacobian, axis Jacobian) at ``q``: what the IK's
        update needs of ``evaluate``, without building the sample."""
        pose, jacobian = self._pose_and_jacobian(q)
        axis = pose[:, 2]  # (a column of a fresh array: contiguous, nobody else's)
        return pose[:, 3], axis, jacobian[3:, :], _axis_jacobian(axis, jacobian)

    def evaluate(self, q: np.ndarray) -> KinematicsSample:
        q = np.asarray(q, dtype=float)
        pose, jacobian = self._pose_and_jacobian(q)
        axis = pose[:, 2].copy()
        return KinematicsSample(
            q=q.copy(),
            tip_position=pose[:, 3].copy(),
            axis=axis,
            jacobian_tip=jacobian[3:, :],
            jacobian_axis=_axis_jacobian(axis, jacobian),
            rotation=np.ascontiguousarray(pose[:, :3]),
            jacobian_angular=jacobian[:3, :],
        )


# ik_status layout.
STATUS_SOLVED = 0  # 1 = this period's plan came from a successful solve, 0 = hold
STATUS_SOLVE_TIME = 1  # wall time of the QP (assembly + osqp), s
STATUS_TIP_ERROR = 2  # |tip(q_0) - target(t)| at the plan's base, m
STATUS_AXIS_ANGLE = 3  # tool axis to drilling axis at the plan's base, rad
STATUS_ITERATIONS = 4  # osqp iterations
STATUS_HOLD_REASON = 5  # HOLD_* code below
STATUS_DEVIATION = 6  # max |q_measured - q_command| at the update, rad | m
STATUS_SIZE = 7
HOLD_NONE, HOLD_DISABLED, HOLD_NO_TRAJECTORY, HOLD_SOLVER, HOLD_BAD_MEASUREMENT = 0, 1, 2, 3, 4


class Ik(LeafSystem):
    """The constrained MPC IK block: drill-tip trajectory and measured joints -> q_cmd.

    .. pydrake_system::

        name: ik
        input_ports:
        - q
        - tip_trajectory
        - enable
        output_ports:
        - q_cmd
        - ik_status

    - ``q`` (8, rad | m): measured joint positions in ARM_JOINTS order. Optional: when
      unconnected the IK assumes the arm follows its command exactly.
    - ``tip_trajectory`` (abstract): an object with ``positions(times) -> (k, 3)`` (m,
      F_R), e.g. the spline's ``TipTrajectory``; ``None`` or unconnected holds.
    - ``enable`` (1): 1 tracks, 0 holds the last command. Optional (unconnected = 1).
    - ``q_cmd`` (8, rad | m): the joint command, a first-order hold from the previous
      command to the newly planned q_1 over one IK period (continuous in time).
    - ``ik_status`` (7): [solved 0/1, solve time s, tip error m, axis angle rad, osqp
      iterations, hold reason (0 none, 1 disabled, 2 no trajectory, 3 solver), max
      |q - q_cmd| rad | m]; see the ``STATUS_*`` constants. The tip error is that of the
      command at the update time t against the target at t + command_lead_s (NaN
      without a trajectory); before the first update the status reads "solved".

    Every 1/rate_hz s (first at ``offset_s``) a periodic discrete update plans from the
    previous command (so a steady servo lag does not accumulate), linearised at that
    command. The command stays
    within ``command_deviation_tolerance`` of the measured joints (a position box, approached
    like a joint limit); when it is further (the arm was pushed or blocked) the plan's
    base moves towards the measurement by at most half of what the velocity and
    acceleration limits allow in a period.
    A failed solve holds.
    The osqp solver lives in the system (created at the first update, then reused), as
    does its warm start; cloned contexts share it.
    """

    def __init__(self, plant: MultibodyPlant, config: IkConfig | None = None,
                 q_initial: np.ndarray | None = None, offset_s: float = 0.0):
        super().__init__()
        self.set_name("ik")
        self._config = config if config is not None else IkConfig()
        self._plant = plant
        self._period = 1.0 / self._config.rate_hz
        limits = arm_joint_limits(plant)
        self._limits = limits
        if q_initial is None:
            q_initial = 0.5 * (limits.lower + limits.upper)
        self._q_initial = np.asarray(q_initial, dtype=float).copy()
        self._mpc: MpcIk | None = None
        self._kinematics: ArmKinematics | None = None
        # Set with the QP: its d (for the status angle), and the target times after the
        # command's time + lead (q_0's, then q_1..q_N's).
        self._drilling_unit: np.ndarray | None = None
        self._target_offsets: np.ndarray | None = None
        n = NUM_ARM_JOINTS
        self._q_port = self.DeclareVectorInputPort("q", n)
        self._trajectory_port = self.DeclareAbstractInputPort(
            "tip_trajectory", AbstractValue.Make(None)
        )
        self._enable_port = self.DeclareVectorInputPort("enable", 1)
        # command: [segment start (8), segment end (8), segment start time, dq_prev (8)]
        self._command_index = self.DeclareDiscreteState(self._initial_command(self._q_initial))
        # Until the first update: "solved", nothing has failed (consumers count failures).
        initial_status = np.zeros(STATUS_SIZE)
        initial_status[STATUS_SOLVED] = 1.0
        self._status_index = self.DeclareDiscreteState(initial_status)
        self.DeclarePeriodicDiscreteUpdateEvent(self._period, offset_s, self._update)
        self.DeclareVectorOutputPort(
            "q_cmd", n, self._calc_q_cmd,
            prerequisites_of_calc={self.time_ticket(), self.xd_ticket()},
        )
        self.DeclareStateOutputPort("ik_status", self._status_index)

    @staticmethod
    def _initial_command(q: np.ndarray, t: float = 0.0) -> np.ndarray:
        return np.concatenate([q, q, [t], np.zeros(NUM_ARM_JOINTS)])

    @property
    def mpc(self) -> MpcIk:
        """The QP (osqp set up once, at first use)."""
        if self._mpc is None:
            self._mpc = MpcIk(self._limits, self._config, self._q_initial)
            self._kinematics = ArmKinematics(self._plant)
            d = self._mpc.drilling_axis
            self._drilling_unit = np.asarray(d, dtype=float) / np.linalg.norm(d)
            self._target_offsets = self._period * np.arange(0, self._mpc.horizon + 1)
        return self._mpc

    def set_initial_command(self, context: Context, q: np.ndarray) -> None:
        """Starts the command at ``q`` (rad | m), at rest, at the context's time."""
        state = context.get_mutable_discrete_state(self._command_index)
        state.SetFromVector(self._initial_command(np.asarray(q, float), context.get_time()))
        if self._mpc is not None:
            self._mpc.reset_warm_start()

    def _calc_q_cmd(self, context: Context, output: BasicVector) -> None:
        # Runs at the plant rate, between long stretches of plant code: Python floats
        # (the same operations as start + fraction * (end - start) in numpy) cost less
        # here than numpy's calls on 8-vectors.
        command = context.get_discrete_state(self._command_index).get_value().tolist()
        n = NUM_ARM_JOINTS
        fraction = min(max((context.get_time() - command[2 * n]) / self._period, 0.0), 1.0)
        output.SetFromVector(
            [command[j] + fraction * (command[n + j] - command[j]) for j in range(n)]
        )

    def _update(self, context: Context, discrete_state: DiscreteValues) -> None:
        n, config, mpc = NUM_ARM_JOINTS, self._config, self.mpc
        t = context.get_time()
        command = context.get_discrete_state(self._command_index).get_value()
        q_previous = command[n : 2 * n].copy()  # the command's value now
        dq_previous = command[2 * n + 1 :]
        has_measured = self._q_port.HasValue(context)
        measured = self._q_port.Eval(context) if has_measured else q_previous
        # A non-finite measurement (a dropped or corrupt arm message) must not reach the
        # kinematics (Drake rejects non-finite positions): hold, and say why; the
        # supervisor stops on the same input.
        measurement_ok = not has_measured or bool(np.isfinite(measured).all())
        if not measurement_ok:
            has_measured, measured = False, q_previous
        enabled = (not self._enable_port.HasValue(context)
                   or float(self._enable_port.Eval(context)[0]) > 0.5)
        trajectory = (self._trajectory_port.Eval(context)
                      if self._trajectory_port.HasValue(context) else None)

        deviation = measured - q_previous
        largest_deviation = float(np.abs(deviation).max())
        tolerance = config.command_deviation_tolerance
        if largest_deviation <= tolerance:
            # The usual case: the command is near the measurement; the base is the command.
            shift, q_base = None, q_previous
        else:  # (also when the deviation is NaN)
            excess = deviation - np.clip(deviation, -tolerance, tolerance)
            # Half of what one period's velocity and acceleration limits allow, so that the
            # QP keeps room to plan (and delta = 0 stays feasible from rest).
            pull = 0.5 * np.minimum(mpc.step_limit, mpc.acceleration_step_limit)
            shift = np.clip(excess, -pull, pull)
            q_base = q_previous + shift
            if not shift.any():
                shift = None
        tip, axis, jacobian_tip, jacobian_axis = self._kinematics._tip_task(q_base)

        tip_error = math.nan  # no trajectory: nothing to compare with
        if trajectory is not None:
            times = (t + config.command_lead_s) + self._target_offsets
            positions = np.asarray(trajectory.positions(times), dtype=float)
            error = tip - positions[0]
            tip_error = math.sqrt(error.dot(error))  # |error|, as np.linalg.norm does it
        if not measurement_ok:
            result = mpc.hold(q_previous, tip, "non-finite measured joints")
            reason = HOLD_BAD_MEASUREMENT
        elif not enabled:
            result, reason = mpc.hold(q_previous, tip, "disabled"), HOLD_DISABLED
        elif trajectory is None:
            result = mpc.hold(q_previous, tip, "no trajectory")
            reason = HOLD_NO_TRAJECTORY
        else:
            box = (measured - tolerance, measured + tolerance) if has_measured else None
            result = mpc._solve(q_base, tip, axis, jacobian_tip, jacobian_axis, positions[1:],
                                dq_previous, shift, box)
            reason = HOLD_NONE if result.solved else HOLD_SOLVER

        # Written into the state's views (no temporary vectors).
        new_command = discrete_state.get_mutable_value(self._command_index)
        new_command[:n] = q_previous
        new_command[n : 2 * n] = result.q_plan[0]
        new_command[2 * n] = t
        new_command[2 * n + 1 :] = result.increments[0]
        status = discrete_state.get_mutable_value(self._status_index)
        status[STATUS_SOLVED] = float(result.solved)
        status[STATUS_SOLVE_TIME] = result.solve_time_s
        status[STATUS_TIP_ERROR] = tip_error
        status[STATUS_AXIS_ANGLE] = _angle_to_unit(axis, self._drilling_unit)
        status[STATUS_ITERATIONS] = result.iterations
        status[STATUS_HOLD_REASON] = reason
        status[STATUS_DEVIATION] = largest_deviation if measurement_ok else math.nan
