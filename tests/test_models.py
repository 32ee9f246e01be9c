"""The work-cell models: they parse, and the arm is the one DESIGN.md describes."""

import numpy as np
import pytest
from pydrake.multibody.parsing import PackageMap
from pydrake.multibody.tree import PrismaticJoint, RevoluteJoint

from craniodrill.diagrams.workcell import (
    APEX_FRAME,
    ARM_JOINTS,
    ARM_MODEL,
    CAMERA_FRAME,
    TIP_FRAME,
    arm_joint_limits,
    make_arm_plant,
)
from craniodrill.models import MODELS_DIR, register_package

# DESIGN.md: COBOTTA (CVR038) joint origin relative to the previous frame, axis, limits.
COBOTTA = {
    "j1": ((0, 0, 0), (0, 0, 1), (-2.618, 2.618)),
    "j2": ((0, 0, 0.18), (0, 1, 0), (-1.047, 1.745)),
    "j3": ((0, 0, 0.165), (0, 1, 0), (0.314, 2.443)),
    "j4": ((-0.012, 0.02, 0.088), (0, 0, 1), (-2.967, 2.967)),
    "j5": ((0, -0.02, 0.0895), (0, 1, 0), (-1.658, 2.356)),
    "j6": ((0, -0.0445, 0.042), (0, 0, 1), (-2.967, 2.967)),
}


@pytest.fixture(scope="module")
def plant():
    return make_arm_plant()


def test_package_map_resolves_the_models_folder():
    package_map = PackageMap.MakeEmpty()
    register_package(package_map)
    assert package_map.GetPath("craniodrill") == str(MODELS_DIR)


def test_arm_has_eight_movable_joints_in_order(plant):
    arm = plant.GetModelInstanceByName(ARM_MODEL)
    movable = [plant.get_joint(i) for i in plant.GetJointIndices(arm)
               if plant.get_joint(i).num_positions() > 0]
    assert [joint.name() for joint in movable] == list(ARM_JOINTS)
    assert plant.num_positions() == 8 and plant.num_actuators() == 8
    assert isinstance(movable[0], RevoluteJoint) and isinstance(movable[1], PrismaticJoint)
    np.testing.assert_array_equal(movable[0].revolute_axis(), [0, 0, 1])  # vertical rail axis


def test_cobotta_limits_axes_and_origins_match_design(plant):
    limits = arm_joint_limits(plant)
    arm = plant.GetModelInstanceByName(ARM_MODEL)
    for index, name in enumerate(ARM_JOINTS[2:], start=2):
        origin, axis, (lower, upper) = COBOTTA[name]
        joint = plant.GetJointByName(name, arm)
        assert limits.lower[index] == lower and limits.upper[index] == upper
        np.testing.assert_allclose(joint.revolute_axis(), axis)
        # Joint origin relative to the previous joint's frame (link frames = joint frames).
        X_parent_joint = joint.frame_on_parent().GetFixedPoseInBodyFrame()
        np.testing.assert_allclose(X_parent_joint.translation(), origin, atol=1e-12)
        np.testing.assert_allclose(X_parent_joint.rotation().matrix(), np.eye(3))
    assert np.all(limits.velocity > 0) and np.all(limits.effort > 0)


def test_rail_passes_through_the_workspace_centre(plant):
    """Turning the rail moves the arm on a circle about the clamp's vertical axis."""
    context = plant.CreateDefaultContext()
    carriage = plant.GetBodyByName("rail_carriage")
    radii = []
    for angle in (-1.0, 0.0, 1.5):
        plant.SetPositions(context, np.r_[angle, np.zeros(7)] + np.r_[0, 0, 0, 0.5, 0.5, 0, 0, 0])
        p = plant.EvalBodyPoseInWorld(context, carriage).translation()
        radii.append(np.hypot(p[0], p[1]))
    np.testing.assert_allclose(radii, radii[0], atol=1e-12)
    assert radii[0] > 0.1


def test_frames_exist_and_tip_axis_is_along_the_bit(plant):
    context = plant.CreateDefaultContext()
    for name in (TIP_FRAME, APEX_FRAME, CAMERA_FRAME):
        plant.GetFrameByName(name)
    plant.GetBodyByName("force_sensor")
    plant.GetBodyByName("specimen_mount")
    X_drill_tip = plant.GetFrameByName(TIP_FRAME).CalcPose(
        context, plant.GetBodyByName("drill").body_frame())
    # The tip frame's +z is the bit direction, pointing out of the tip (away from the flange).
    np.testing.assert_allclose(X_drill_tip.rotation().matrix(), np.eye(3))
    assert X_drill_tip.translation()[2] > 0.05
    X_W_camera = plant.GetFrameByName(CAMERA_FRAME).CalcPoseInWorld(context)
    np.testing.assert_allclose(X_W_camera.rotation().col(2), [0, 0, -1], atol=1e-12)
    apex = plant.GetFrameByName(APEX_FRAME).CalcPoseInWorld(context).translation()
    assert X_W_camera.translation()[2] > apex[2] + 0.1  # looks down from well above


def test_assumed_dimensions_are_written_in_the_model_file():
    text = (MODELS_DIR / "arm8.sdf").read_text()
    for phrase in ("rail radius", "stage stroke", "drill length"):
        assert phrase in text
    assert "working distance" in (MODELS_DIR / "top_camera.sdf").read_text()
