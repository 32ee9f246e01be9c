"""The work cell's models in a MultibodyPlant, and the arm's named frames and postures.

Everything geometric comes from the model files in ``models/`` (the single source of
truth); this module only loads them and asks the plant.
"""

from __future__ import annotations

import dataclasses as dc
import functools

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.inverse_kinematics import InverseKinematics
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant
from pydrake.solvers import Solve

from craniodrill.models import WORKCELL_DIRECTIVES, register_package

ARM_MODEL = "arm8"
ARM_JOINTS = ("rail", "stage", "j1", "j2", "j3", "j4", "j5", "j6")
NUM_ARM_JOINTS = len(ARM_JOINTS)
TIP_FRAME = "drill_tip"
APEX_FRAME = "specimen_apex_nominal"
CAMERA_FRAME = "top_camera"
FORCE_SENSOR_BODY = "force_sensor"


def add_workcell(plant: MultibodyPlant) -> None:
    """Adds the arm, the clamp and the camera (``models/workcell.dmd.yaml``) to ``plant``."""
    parser = Parser(plant)
    register_package(parser.package_map())
    parser.AddModels(url=WORKCELL_DIRECTIVES)


@functools.lru_cache(maxsize=4)
def make_arm_plant(time_step: float = 0.0) -> MultibodyPlant:
    """A finalized plant of the work cell alone, for kinematics (IK, tool pose).

    Shared and read-only: parsed once per process (a trial's builders all ask for it, and
    ``solve_tool_posture``'s cache is keyed on the plant). Make your own Context from it;
    never change the plant itself.
    """
    plant = MultibodyPlant(time_step)
    add_workcell(plant)
    plant.Finalize()
    return plant


@dc.dataclass(frozen=True)
class JointLimits:
    """Position (rad or m), velocity (rad/s or m/s) and effort limits, in ARM_JOINTS order."""

    lower: np.ndarray
    upper: np.ndarray
    velocity: np.ndarray
    effort: np.ndarray

    @property
    def span(self) -> np.ndarray:
        return self.upper - self.lower


def arm_joint_limits(plant: MultibodyPlant) -> JointLimits:
    instance = plant.GetModelInstanceByName(ARM_MODEL)
    joints = [plant.GetJointByName(name, instance) for name in ARM_JOINTS]
    actuators = [plant.get_joint_actuator(index) for index in plant.GetJointActuatorIndices()]
    effort_by_joint = {actuator.joint().name(): actuator.effort_limit() for actuator in actuators}
    return JointLimits(
        lower=np.array([j.position_lower_limits()[0] for j in joints]),
        upper=np.array([j.position_upper_limits()[0] for j in joints]),
        velocity=np.array([j.velocity_upper_limits()[0] for j in joints]),
        effort=np.array([effort_by_joint[j.name()] for j in joints]),
    )


def nominal_apex(plant: MultibodyPlant) -> np.ndarray:
    """The nominal specimen apex in F_R (the clamp model's ``specimen_apex_nominal``), m."""
    context = plant.CreateDefaultContext()
    return plant.GetFrameByName(APEX_FRAME).CalcPoseInWorld(context).translation().copy()


def solve_tool_posture(
    plant: MultibodyPlant,
    tip_position: np.ndarray,
    joint_margin: float = 0.15,
    q_seed: np.ndarray | None = None,
) -> np.ndarray:
    """Joint positions that put the drill tip at ``tip_position`` (F_R, m) with the tool
    axis pointing straight down, every joint at least ``joint_margin`` of its range from a
    limit, as close as possible to ``q_seed`` (default: mid-range).

    Raises ValueError if no such posture exists.
    """
    return _solve_tool_posture_cached(
        plant, tuple(np.round(tip_position, 12)), joint_margin,
        None if q_seed is None else tuple(q_seed),
    ).copy()


@functools.lru_cache(maxsize=64)
def _solve_tool_posture_cached(plant, tip_position, joint_margin, q_seed) -> np.ndarray:
    limits = arm_joint_limits(plant)
    target = np.asarray(tip_position)
    seed = 0.5 * (limits.lower + limits.upper) if q_seed is None else np.asarray(q_seed)
    ik = InverseKinematics(plant, plant.CreateDefaultContext())
    tip = plant.GetFrameByName(TIP_FRAME)
    ik.AddPositionConstraint(tip, np.zeros(3), plant.world_frame(), target, target)
    ik.AddAngleBetweenVectorsConstraint(
        plant.world_frame(), np.array([0.0, 0.0, -1.0]), tip, np.array([0.0, 0.0, 1.0]), 0.0, 0.0
    )
    program = ik.get_mutable_prog()
    margin = joint_margin * limits.span
    program.AddBoundingBoxConstraint(limits.lower + margin, limits.upper - margin, ik.q())
    program.AddQuadraticErrorCost(np.eye(len(seed)), seed, ik.q())
    program.SetInitialGuess(ik.q(), seed)
    result = Solve(program)
    if not result.is_success():
        raise ValueError(
            f"no arm posture puts the drill tip at {np.round(target, 4).tolist()} m with the "
            f"tool axis vertical and joints {joint_margin:.0%} inside their limits"
        )
    return result.GetSolution(ik.q())


def tip_pose(plant: MultibodyPlant, q: np.ndarray) -> RigidTransform:
    """X_R_tip for the arm at ``q`` (a convenience for tests and tools, not hot loops)."""
    context = plant.CreateDefaultContext()
    plant.SetPositions(context, plant.GetModelInstanceByName(ARM_MODEL), q)
    return plant.GetFrameByName(TIP_FRAME).CalcPoseInWorld(context)


def solve_retract_posture(plant: MultibodyPlant, q: np.ndarray, distance: float) -> np.ndarray:
    """The posture that backs the drill tip ``distance`` (m) out along its tool axis from
    posture ``q``, keeping the tool orientation, within the joint limits and as close to
    ``q`` as possible. Falls back to ``q`` (hold) if no such posture exists."""
    context = plant.CreateDefaultContext()
    plant.SetPositions(context, q)
    tip = plant.GetFrameByName(TIP_FRAME)
    X_R_tip = tip.CalcPoseInWorld(context)
    target = X_R_tip.translation() - distance * X_R_tip.rotation().col(2)
    ik = InverseKinematics(plant, plant.CreateDefaultContext())
    ik.AddPositionConstraint(tip, np.zeros(3), plant.world_frame(), target, target)
    ik.AddOrientationConstraint(
        plant.world_frame(), X_R_tip.rotation(), tip, RotationMatrix(), 1e-4
    )
    program = ik.get_mutable_prog()
    program.AddQuadraticErrorCost(np.eye(len(q)), q, ik.q())
    program.SetInitialGuess(ik.q(), q)
    result = Solve(program)
    return result.GetSolution(ik.q()) if result.is_success() else np.array(q, dtype=float)
