"""IK benchmark: our MPC IK against Drake's DoDifferentialInverseKinematics.

Both run a pure kinematic loop (no dynamics: the arm is where it was commanded) along a
representative drilling path: the 8 mm circle about the nominal apex, one turn per 16 s,
starting 0.3 mm above the apex and descending at 6 um/s, with the height modulated by a
0.2 mm sinusoid in phi (a tilted shell). Tracking is the tip from forward kinematics
against the target at the same time. Only the solves are timed (the kinematics
separately), with ``time.perf_counter`` on this machine's CPU. Each loop runs ``repeats``
times and the timings of the repeat with the lowest median are reported (the tracking is
identical between repeats): on a shared machine that discards other tenants' bursts.
"""

import dataclasses as dc
import math
import time

import numpy as np
from pydrake.multibody.inverse_kinematics import (
    DifferentialInverseKinematicsParameters,
    DifferentialInverseKinematicsStatus,
    DoDifferentialInverseKinematics,
)

from craniodrill.diagrams.workcell import (
    arm_joint_limits,
    make_arm_plant,
    nominal_apex,
    solve_tool_posture,
)
from craniodrill.systems.ik import ArmKinematics, IkConfig, MpcIk, axis_angle


@dc.dataclass(frozen=True)
class CircleTipPath:
    """The benchmark's tip path (F_R, m, s), with the spline's ``positions``/``velocities``."""

    center: tuple[float, float, float]  # circle centre at the start height, m
    radius: float = 0.004  # m
    period_s: float = 16.0  # one turn, s
    descent_velocity: float = -6.0e-6  # dz/dt, m/s
    height_amplitude: float = 2.0e-4  # z modulation amplitude (in sin phi), m
    phi_start: float = -math.pi  # rad

    def _phase(self, times: np.ndarray) -> np.ndarray:
        return self.phi_start + 2.0 * math.pi * np.asarray(times, float) / self.period_s

    def positions(self, times: np.ndarray) -> np.ndarray:
        times = np.atleast_1d(np.asarray(times, float))
        phi = self._phase(times)
        x0, y0, z0 = self.center
        z = (z0 + self.descent_velocity * times
             + self.height_amplitude * (np.sin(phi) - math.sin(self.phi_start)))
        return np.column_stack([x0 + self.radius * np.cos(phi), y0 + self.radius * np.sin(phi), z])

    def velocities(self, times: np.ndarray) -> np.ndarray:
        times = np.atleast_1d(np.asarray(times, float))
        phi = self._phase(times)
        rate = 2.0 * math.pi / self.period_s
        return np.column_stack([
            -rate * self.radius * np.sin(phi),
            rate * self.radius * np.cos(phi),
            self.descent_velocity + rate * self.height_amplitude * np.cos(phi),
        ])


def _start(plant, path: CircleTipPath) -> np.ndarray:
    return solve_tool_posture(plant, path.positions([0.0])[0], joint_margin=0.15)


def _best_of(runs: list[dict]) -> dict:
    """The run with the lowest median solve time, its kinematics timing the lowest too."""
    best = dict(min(runs, key=lambda run: run["solve_ms_median"]))
    best["kinematics_ms_median"] = min(run["kinematics_ms_median"] for run in runs)
    return best


def _summary(errors, angles, within, solve_ms, kinematics_ms) -> dict:
    errors = np.asarray(errors)
    return {
        "solve_ms_median": float(np.median(solve_ms)),
        "solve_ms_p99": float(np.percentile(solve_ms, 99)),
        "kinematics_ms_median": float(np.median(kinematics_ms)),
        "tracking_rms_um": float(1e6 * np.sqrt(np.mean(np.sum(errors**2, axis=1)))),
        "tracking_max_um": float(1e6 * np.max(np.linalg.norm(errors, axis=1))),
        "max_axis_angle_deg": float(np.degrees(np.max(angles))),
        "joints_within_limits": bool(np.all(within)),
    }


def run_mpc_ik(horizon: int, seconds: float, config: IkConfig | None = None,
               repeats: int = 3) -> dict:
    """Our IK along the benchmark path at horizon N; per-step statistics."""
    config = dc.replace(config or IkConfig(), horizon=int(horizon))
    return _best_of([_run_mpc_ik_once(seconds, config) for _ in range(max(1, repeats))])


def _run_mpc_ik_once(seconds: float, config: IkConfig) -> dict:
    plant = make_arm_plant()
    limits = arm_joint_limits(plant)
    kinematics = ArmKinematics(plant)
    path = CircleTipPath(center=tuple(nominal_apex(plant) + [0.0, 0.0, 3.0e-4]))
    q = _start(plant, path)
    mpc = MpcIk(limits, config, q)
    h = mpc.period
    steps = int(round(seconds / h))
    dq_previous = np.zeros_like(q)
    errors, angles, within, solve_ms, kinematics_ms, holds = [], [], [], [], [], 0
    offsets = h * np.arange(1, mpc.horizon + 1)
    for step in range(steps + 1):
        t = step * h
        started = time.perf_counter()
        sample = kinematics.evaluate(q)
        kinematics_ms.append(1e3 * (time.perf_counter() - started))
        if step > 0:  # the command of the previous step, against the target now
            errors.append(sample.tip_position - path.positions([t])[0])
            angles.append(axis_angle(sample.axis, mpc.drilling_axis))
            within.append(np.all(q >= mpc.lower - 1e-9) and np.all(q <= mpc.upper + 1e-9))
        if step == steps:
            break
        result = mpc.solve(sample, path.positions(t + offsets), dq_previous)
        solve_ms.append(1e3 * result.solve_time_s)
        holds += not result.solved
        q, dq_previous = result.q_plan[0], result.increments[0]
    summary = _summary(errors, angles, within, solve_ms, kinematics_ms)
    summary["holds"] = holds
    return summary


def run_drake_diffik(seconds: float, config: IkConfig | None = None, repeats: int = 3) -> dict:
    """Drake's DoDifferentialInverseKinematics along the same path, same limits.

    The commanded spatial velocity, in the tip frame E: translational = the secant to the
    next target (target velocity plus position-error feedback with gain 1/h), angular =
    the rotation that takes the tool axis onto the drilling axis in one step; the row for
    rotation about the tool's own z axis is dropped (the end-effector velocity flag
    [True, True, False, True, True, True]). q += v h.
    """
    config = config or IkConfig()
    return _best_of([_run_drake_diffik_once(seconds, config) for _ in range(max(1, repeats))])


def _run_drake_diffik_once(seconds: float, config: IkConfig) -> dict:
    plant = make_arm_plant()
    limits = arm_joint_limits(plant)
    kinematics = ArmKinematics(plant)
    path = CircleTipPath(center=tuple(nominal_apex(plant) + [0.0, 0.0, 3.0e-4]))
    q = _start(plant, path)
    reference = MpcIk(limits, dc.replace(config, horizon=1), q)  # same limits and margins
    h = 1.0 / config.rate_hz
    parameters = DifferentialInverseKinematicsParameters(q.size, q.size)
    parameters.set_time_step(h)
    parameters.set_joint_position_limits((reference.lower, reference.upper))
    velocity = reference.step_limit / h
    parameters.set_joint_velocity_limits((-velocity, velocity))
    acceleration = reference.acceleration_step_limit / h**2
    parameters.set_joint_acceleration_limits((-acceleration, acceleration))
    flag = [True, True, False, True, True, True]
    parameters.set_end_effector_velocity_flag(flag)
    rows = np.flatnonzero(flag)
    d = reference.drilling_axis
    v = np.zeros_like(q)
    steps = int(round(seconds / h))
    errors, angles, within, solve_ms, kinematics_ms, failures = [], [], [], [], [], 0
    for step in range(steps + 1):
        t = step * h
        started = time.perf_counter()
        sample = kinematics.evaluate(q)
        kinematics_ms.append(1e3 * (time.perf_counter() - started))
        if step > 0:
            errors.append(sample.tip_position - path.positions([t])[0])
            angles.append(axis_angle(sample.axis, d))
            within.append(np.all(q >= reference.lower - 1e-9)
                          and np.all(q <= reference.upper + 1e-9))
        if step == steps:
            break
        linear = (path.positions([t + h])[0] - sample.tip_position) / h
        cross = np.cross(sample.axis, d)
        angle = axis_angle(sample.axis, d)
        norm = np.linalg.norm(cross)
        angular = cross / norm * angle / h if norm > 1e-15 else np.zeros(3)
        rotation_e_w = sample.rotation.T
        spatial_velocity = np.concatenate([rotation_e_w @ angular, rotation_e_w @ linear])
        jacobian = np.vstack([rotation_e_w @ sample.jacobian_angular,
                              rotation_e_w @ sample.jacobian_tip])
        started = time.perf_counter()
        result = DoDifferentialInverseKinematics(
            q, v, spatial_velocity[rows], jacobian[rows], parameters
        )
        solve_ms.append(1e3 * (time.perf_counter() - started))
        if result.status == DifferentialInverseKinematicsStatus.kSolutionFound:
            v = np.asarray(result.joint_velocities).reshape(-1)
        else:
            failures += 1
            v = np.zeros_like(q)
        q = q + v * h
    summary = _summary(errors, angles, within, solve_ms, kinematics_ms)
    summary["failures"] = failures
    return summary


def benchmark_ik(horizons: tuple[int, ...] | None = None, seconds: float = 16.0,
                 config: IkConfig | None = None, repeats: int = 3) -> dict:
    """Flat dict of IK timings (ms), tracking (um), axis angle (deg), per horizon, and
    the Drake DiffIK peer's. Default horizons: (1, config.horizon); ``seconds`` of the
    path (16 s = one turn, 800 solves at 50 Hz) per loop, each loop ``repeats`` times."""
    config = config or IkConfig()
    if horizons is None:
        horizons = tuple(dict.fromkeys((1, int(config.horizon))))
    report: dict = {"ik_benchmark_seconds": float(seconds), "ik_rate_hz": float(config.rate_hz),
                    "ik_benchmark_repeats": int(repeats)}
    drake = run_drake_diffik(seconds, config, repeats)
    for key, value in drake.items():
        report[f"drake_diffik_{key}"] = value
    for horizon in horizons:
        ours = run_mpc_ik(horizon, seconds, config, repeats)
        for key, value in ours.items():
            report[f"ik_{key}_n{horizon}"] = value
        report[f"ik_to_drake_solve_ms_ratio_n{horizon}"] = (
            ours["solve_ms_median"] / drake["solve_ms_median"]
        )
    return report


if __name__ == "__main__":  # pragma: no cover - manual run
    import json

    print(json.dumps(benchmark_ik(), indent=2))
