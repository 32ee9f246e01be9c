"""The Meshcat overlay: its geometry on hand-made cases, the block in a small stepped
diagram, and the full trial diagram drawing it (Meshcat on localhost only)."""

from __future__ import annotations

import numpy as np
import pytest
from pydrake.geometry import Meshcat, MeshcatParams
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from craniodrill.systems.meshcat_overlay import (
    PREFIX,
    MeshcatOverlay,
    completion_colors,
    groove_mesh,
    plane_patch,
    ring_faces,
    surface_disk,
)
from craniodrill.systems.spline import fit_tip_trajectory


@pytest.fixture(scope="module")
def meshcat():
    return Meshcat(MeshcatParams(host="localhost"))


def test_ring_faces_close_the_band_and_use_every_vertex():
    faces = ring_faces(4, 3)
    assert faces.shape == (3, 16) and faces.dtype == np.int32
    assert set(faces.ravel()) == set(range(12))
    assert [0, 1, 5] in faces.T.tolist() and [3, 0, 4] in faces.T.tolist()  # wraps round


def test_groove_mesh_puts_three_rings_at_the_points_heights():
    z = np.array([1.0, 2.0, 3.0, 4.0])
    vertices, faces, colors = groove_mesh((1.0, 2.0), 1.0, 0.1, z, np.array([0, 1, np.nan, 0.5]))
    assert vertices.shape == (3, 12) and colors.shape == (3, 12) and faces.shape == (3, 16)
    # Point 0 is at -pi: inner ring x = 1 - 0.9, centre 1 - 1.0, outer 1 - 1.1.
    assert vertices[:, 0] == pytest.approx([0.1, 2.0, 1.0])
    assert vertices[:, 4] == pytest.approx([0.0, 2.0, 1.0])
    assert vertices[:, 8] == pytest.approx([-0.1, 2.0, 1.0])
    assert vertices[:, 6] == pytest.approx([2.0, 2.0, 3.0])  # point 2 at 0 rad, centre ring
    viridis_0, viridis_1 = [0.267004, 0.004874, 0.329415], [0.993248, 0.906157, 0.143936]
    assert colors[:, 0] == pytest.approx(viridis_0, abs=1e-6)
    assert colors[:, 5] == pytest.approx(viridis_1, abs=1e-6)
    assert colors[:, 10] == pytest.approx([0.5, 0.5, 0.5])  # NaN: no estimate


def test_completion_colors_are_clipped():
    assert completion_colors(np.array([-1.0, 2.0])) == pytest.approx(
        completion_colors(np.array([0.0, 1.0])))


def test_plane_patch_lies_on_the_plane_and_is_none_without_one():
    patch = plane_patch(np.array([0.1, -0.2, 0.03]), (0.01, 0.02), 0.005)
    assert patch.num_triangles() == 2
    for i in range(patch.num_vertices()):
        x, y, z = patch.vertex(i)
        assert z == pytest.approx(0.1 * x - 0.2 * y + 0.03)
        assert max(abs(x - 0.01), abs(y - 0.02)) == pytest.approx(0.005)
    assert plane_patch(np.array([np.nan, 0.0, 0.0]), (0, 0), 1.0) is None


def test_surface_disk_samples_the_surface():
    disk = surface_disk(lambda x, y: 0.5 * x - y, (1.0, -1.0), 2.0, rings=3, sectors=8)
    assert disk.num_vertices() == 1 + 3 * 8 and disk.num_triangles() == 8 + 2 * 8 * 2
    radii = []
    for i in range(disk.num_vertices()):
        x, y, z = disk.vertex(i)
        assert z == pytest.approx(0.5 * x - y)
        radii.append(np.hypot(x - 1.0, y + 1.0))
    assert max(radii) == pytest.approx(2.0)


def test_overlay_block_publishes_and_hides_the_plane_until_there_is_one(meshcat):
    n = 16
    builder = DiagramBuilder()
    overlay = builder.AddSystem(MeshcatOverlay(meshcat, n, (0.0, 0.0), 8e-3, 0.25e-3,
                                               rate_hz=10.0, show_truth=True,
                                               surface_height=lambda x, y: 0 * x))
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    overlay_context = overlay.GetMyContextFromRoot(context)
    z = np.full(n, -1e-4)
    trajectory = fit_tip_trajectory((0.0, 0.0), 8e-3, z, 16.0)
    overlay.GetInputPort("c").FixValue(overlay_context, np.zeros(n))
    overlay.GetInputPort("z_points").FixValue(overlay_context, z)
    overlay.GetInputPort("plane").FixValue(overlay_context, np.full(3, np.nan))
    overlay.GetInputPort("tip_trajectory").FixValue(overlay_context, trajectory)
    overlay.GetInputPort("completion_true").FixValue(overlay_context, np.zeros(n))
    meshcat.Delete(PREFIX)
    simulator = Simulator(diagram, context)
    simulator.Initialize()
    for name in ("specimen", "groove", "truth", "spline", "plane"):
        assert meshcat.HasPath(f"{PREFIX}/{name}"), name
    before = meshcat.StaticHtml()
    overlay.GetInputPort("c").FixValue(overlay_context, np.ones(n))
    overlay.GetInputPort("plane").FixValue(overlay_context, np.array([0.0, 0.0, -1e-4]))
    simulator.AdvanceTo(0.15)  # one periodic publish later
    assert meshcat.StaticHtml() != before  # the groove's colours and the plane changed


def test_trial_diagram_draws_the_overlay(meshcat):
    from craniodrill.diagrams.scenario import load_scenario
    from craniodrill.diagrams.trial import build_trial

    meshcat.Delete(PREFIX)
    trial = build_trial(load_scenario(None, ["perception.mode=oracle"]), meshcat=meshcat)
    assert trial.diagram.HasSubsystemNamed("meshcat_overlay")
    simulator = Simulator(trial.diagram)
    simulator.Initialize()
    simulator.AdvanceTo(0.5)
    for name in ("specimen", "groove", "truth", "spline", "plane"):
        assert meshcat.HasPath(f"{PREFIX}/{name}"), name
