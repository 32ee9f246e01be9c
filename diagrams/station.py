"""The station: the arm the controller drives, simulated or on the lab's LCM drivers.

``make_station(scenario, hardware=False)`` returns a Diagram named ``station`` whose
exported ports are the same in both modes, so the controller never knows which one it
drives (after manipulation's ``MakeHardwareStation``):

.. pydrake_system::

    name: station
    input_ports:
    - arm.position_commanded
    output_ports:
    - arm.position_measured
    - arm.velocity_estimated
    - arm.tool_pose

``arm.position_commanded`` / ``arm.position_measured`` / ``arm.velocity_estimated``: 8
joints in ``ARM_JOINTS`` order (rad; the stage in m, m/s). ``arm.tool_pose``: abstract
``RigidTransform`` X_R_tip of the ``drill_tip`` frame in F_R (computed from the measured
joint positions, in both modes). The simulated station also exports ``query_object``
and ``body_poses`` for cameras and visualisers.

Simulated: a discrete MultibodyPlant (time step ``simulation.time_step``) + SceneGraph;
each joint has a PD-controlled actuator (``PdControllerGains``) tracking the commanded
position, with the desired velocity from a discrete derivative of the command and the
gravity torques fed forward (Drake's ``InverseDynamics`` in gravity-compensation mode),
as a servo drive with gravity compensation would. Gains come from the scenario's servo
bandwidth and damping ratio and the arm's mass-matrix diagonal at home (reflected rotor
inertia included): ``kp = M_ii w^2``, ``kd = 2 zeta M_ii w``.
"""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import Meshcat, MeshcatVisualizer
from pydrake.math import RigidTransform
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlant, MultibodyPlantConfig
from pydrake.multibody.tree import PdControllerGains
from pydrake.systems.controllers import InverseDynamics
from pydrake.systems.framework import Diagram, DiagramBuilder, LeafSystem
from pydrake.systems.primitives import (
    Selector,
    SelectorParams,
    StateInterpolatorWithDiscreteDerivative,
)

from craniodrill.diagrams.scenario import Scenario
from craniodrill.diagrams.workcell import (
    ARM_JOINTS,
    ARM_MODEL,
    NUM_ARM_JOINTS,
    TIP_FRAME,
    add_workcell,
    make_arm_plant,
    nominal_apex,
    solve_tool_posture,
)


class ToolPose(LeafSystem):
    """Forward kinematics of the drill tip from joint positions.

    .. pydrake_system::

        name: tool_pose
        input_ports:
        - q
        output_ports:
        - tool_pose

    ``q``: 8 joint positions (rad | m). ``tool_pose``: abstract RigidTransform X_R_tip.
    Uses its own kinematics plant, so it works identically against the hardware station.
    """

    def __init__(self, plant: MultibodyPlant | None = None):
        super().__init__()
        self._plant = plant if plant is not None else make_arm_plant()
        self._plant_context = self._plant.CreateDefaultContext()
        self._tip = self._plant.GetFrameByName(TIP_FRAME)
        q = self.DeclareVectorInputPort("q", NUM_ARM_JOINTS)
        self.DeclareAbstractOutputPort(
            "tool_pose", lambda: AbstractValue.Make(RigidTransform()), self._calc_tool_pose,
            prerequisites_of_calc={self.input_port_ticket(q.get_index())},
        )

    def _calc_tool_pose(self, context, output) -> None:
        self._plant.SetPositions(self._plant_context, self.get_input_port(0).Eval(context))
        output.set_value(self._tip.CalcPoseInWorld(self._plant_context))


def home_tip_position(plant: MultibodyPlant, scenario: Scenario) -> np.ndarray:
    """The documented home tip position: ``station.home_height`` above the circle centre
    at the nominal apex height (F_R, m)."""
    apex = nominal_apex(plant)
    x0, y0 = scenario.planner.center
    return np.array([x0, y0, apex[2] + scenario.station.home_height])


def home_posture(scenario: Scenario, plant: MultibodyPlant | None = None) -> np.ndarray:
    """The home joint positions: tip at ``home_tip_position``, tool axis vertical (down),
    every joint ``station.home_joint_margin`` of its range inside its limits."""
    plant = plant if plant is not None else make_arm_plant()
    return solve_tool_posture(
        plant, home_tip_position(plant, scenario), scenario.station.home_joint_margin
    )


def servo_gains(
    scenario: Scenario, q_home: np.ndarray, plant: MultibodyPlant | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(kp, kd) per joint from the servo bandwidth and the mass-matrix diagonal at home."""
    plant = plant if plant is not None else make_arm_plant()
    context = plant.CreateDefaultContext()
    plant.SetPositions(context, q_home)
    inertia = np.diag(plant.CalcMassMatrix(context))
    omega = 2.0 * np.pi * scenario.station.servo_bandwidth_hz
    zeta = scenario.station.servo_damping_ratio
    return inertia * omega**2, 2.0 * zeta * inertia * omega


def make_station(
    scenario: Scenario,
    hardware: bool = False,
    meshcat: Meshcat | None = None,
    q_initial: np.ndarray | None = None,
) -> Diagram:
    """Builds the station Diagram (see the module docstring). ``q_initial`` (default: the
    home posture) is where the simulated arm starts."""
    if hardware:
        from craniodrill.hardware.station import make_hardware_station

        return make_hardware_station(scenario)
    return _make_sim_station(scenario, meshcat, q_initial)


def _make_sim_station(
    scenario: Scenario, meshcat: Meshcat | None, q_initial: np.ndarray | None
) -> Diagram:
    kinematics = make_arm_plant()
    q_home = home_posture(scenario, kinematics)
    q_start = q_home if q_initial is None else np.asarray(q_initial, dtype=float)
    kp, kd = servo_gains(scenario, q_home, kinematics)

    builder = DiagramBuilder()
    time_step = scenario.simulation.time_step
    plant, scene_graph = AddMultibodyPlant(
        MultibodyPlantConfig(time_step=time_step, use_sampled_output_ports=False), builder
    )
    add_workcell(plant)
    arm = plant.GetModelInstanceByName(ARM_MODEL)
    for index, name in enumerate(ARM_JOINTS):
        actuator = plant.GetJointActuatorByName(name, arm)  # SDF names actuators after joints
        actuator.set_controller_gains(PdControllerGains(p=kp[index], d=kd[index]))
    plant.Finalize()
    plant.SetDefaultPositions(arm, q_start)

    interpolator = builder.AddNamedSystem(
        "arm.command_interpolator",
        StateInterpolatorWithDiscreteDerivative(NUM_ARM_JOINTS, time_step, True),
    )
    builder.Connect(interpolator.get_output_port(), plant.get_desired_state_input_port(arm))
    builder.ExportInput(interpolator.get_input_port(), "arm.position_commanded")

    gravity = builder.AddNamedSystem(
        "arm.gravity_compensation",
        InverseDynamics(plant, InverseDynamics.InverseDynamicsMode.kGravityCompensation),
    )
    builder.Connect(plant.get_state_output_port(arm), gravity.get_input_port_estimated_state())
    builder.Connect(
        gravity.get_output_port_generalized_force(), plant.get_actuation_input_port(arm)
    )

    # A Selector, not a Demultiplexer: its outputs depend on its input only, where a
    # Demultiplexer's depend on time too, so that every step of the simulator would
    # recompute the tool pose (and all else downstream of the measured joints).
    demux = builder.AddNamedSystem("arm.state_demux", _state_splitter())
    builder.Connect(plant.get_state_output_port(arm), demux.get_input_port())
    builder.ExportOutput(demux.get_output_port(0), "arm.position_measured")
    builder.ExportOutput(demux.get_output_port(1), "arm.velocity_estimated")

    tool_pose = builder.AddNamedSystem("arm.tool_pose_calculator", ToolPose(kinematics))
    builder.Connect(demux.get_output_port(0), tool_pose.get_input_port(0))
    builder.ExportOutput(tool_pose.get_output_port(0), "arm.tool_pose")

    builder.ExportOutput(scene_graph.get_query_output_port(), "query_object")
    builder.ExportOutput(plant.get_body_poses_output_port(), "body_poses")
    if meshcat is not None:
        MeshcatVisualizer.AddToBuilder(builder, scene_graph, meshcat)

    station = builder.Build()
    station.set_name("station")
    return station


def _state_splitter() -> Selector:
    """(q, v) of the arm's 16-vector state as two 8-vectors (outputs 0 and 1)."""
    params = SelectorParams()
    params.inputs = [SelectorParams.InputPortParams(name="state", size=2 * NUM_ARM_JOINTS)]
    params.outputs = [
        SelectorParams.OutputPortParams(
            name=name,
            selections=[
                SelectorParams.OutputSelection(input_port_index=0, input_offset=offset + j)
                for j in range(NUM_ARM_JOINTS)
            ],
        )
        for name, offset in (("position", 0), ("velocity", NUM_ARM_JOINTS))
    ]
    return Selector(params)


def station_plant(station: Diagram) -> MultibodyPlant:
    """The simulated station's MultibodyPlant."""
    return station.GetSubsystemByName("plant")
