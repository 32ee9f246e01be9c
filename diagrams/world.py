"""The simulated world around the station: the specimen, the force sensor under the
clamp, the microscope camera above it (image modes, or ``perception.camera_in_oracle``)
and the observer who stops a trial on significant membrane damage.

Only the world (and the oracle completion block) reads ground truth.
"""

from __future__ import annotations

import dataclasses as dc

import numpy as np
from pydrake.systems.framework import Diagram, DiagramBuilder, OutputPort

from craniodrill.diagrams.scenario import Scenario
from craniodrill.diagrams.workcell import CAMERA_FRAME, make_arm_plant, nominal_apex
from craniodrill.systems.camera import Camera, CameraModel
from craniodrill.systems.force_sensor import ForceSensor
from craniodrill.systems.observer import Observer
from craniodrill.systems.specimen import Specimen, SpecimenModel


@dc.dataclass
class World:
    model: SpecimenModel
    specimen: Specimen
    force_sensor: ForceSensor
    observer: Observer
    camera: Camera | None = None

    def sources(self) -> dict[str, OutputPort]:
        """The world's signals under the names the controller reads."""
        sources = {
            "force_sensor.force": self.force_sensor.GetOutputPort("force"),
            "specimen.completion_true": self.specimen.GetOutputPort("completion_true"),
            "e_stop": self.observer.GetOutputPort("intervened"),
        }
        if self.camera is not None:
            sources["camera.rgb_image"] = self.camera.GetOutputPort("rgb_image")
        return sources


def camera_pose() -> np.ndarray:
    """X_R_C of the work cell's ``top_camera`` frame (4 x 4)."""
    plant = make_arm_plant()
    pose = plant.GetFrameByName(CAMERA_FRAME).CalcPoseInWorld(plant.CreateDefaultContext())
    return pose.GetAsMatrix4()


def needs_camera(scenario: Scenario) -> bool:
    return scenario.perception.mode != "oracle" or scenario.perception.camera_in_oracle


def make_specimen_model(scenario: Scenario) -> SpecimenModel:
    planner = scenario.planner
    return SpecimenModel(
        scenario.specimen, apex_nominal=nominal_apex(make_arm_plant()),
        center=planner.center, diameter=planner.diameter, n=planner.n,
    )


def add_world(
    builder: DiagramBuilder, scenario: Scenario, station: Diagram,
    model: SpecimenModel | None = None,
) -> World:
    """Adds ``specimen``, ``force_sensor`` and ``observer`` and wires them to the station's
    tool pose."""
    model = model if model is not None else make_specimen_model(scenario)
    specimen = builder.AddNamedSystem(
        "specimen", Specimen(model, update_hz=scenario.specimen.update_hz)
    )
    force_sensor = builder.AddNamedSystem("force_sensor", ForceSensor(scenario.force))
    observer = builder.AddNamedSystem("observer", Observer(scenario.observer))
    builder.Connect(station.GetOutputPort("arm.tool_pose"), specimen.GetInputPort("tip_pose"))
    builder.Connect(
        specimen.GetOutputPort("reaction_force"), force_sensor.GetInputPort("reaction_force")
    )
    builder.Connect(
        specimen.GetOutputPort("membrane_depth"), observer.GetInputPort("membrane_depth")
    )
    camera = None
    if needs_camera(scenario):
        camera = builder.AddSystem(
            Camera(CameraModel(model, camera_pose(), scenario.perception.camera))
        )
        builder.Connect(station.GetOutputPort("arm.tool_pose"), camera.GetInputPort("tip_pose"))
        builder.Connect(
            specimen.GetOutputPort("specimen_state"), camera.GetInputPort("specimen_state")
        )
    return World(model=model, specimen=specimen, force_sensor=force_sensor, observer=observer,
                 camera=camera)
