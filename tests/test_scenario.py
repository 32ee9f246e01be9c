"""Scenario loading: defaults, files, overrides, and one-line errors naming file and key."""

import subprocess
import sys

import numpy as np
import pytest

from craniodrill.diagrams.scenario import (
    Scenario,
    ScenarioError,
    breakthrough_ratio_for,
    damper_reads_image,
    default_scenario_yaml,
    load_scenario,
    max_residual_for,
    planning_mode,
    touch_level_for,
)


def test_default_scenario_has_the_design_keys():
    scenario = load_scenario()
    assert scenario == Scenario()
    assert scenario.specimen.kind == "egg"
    # The default is the full system (issue 5, item 8): image + force fused, plane fitting.
    assert scenario.perception.mode == "image_force"
    assert scenario.planner.plane_fit
    assert scenario.planner.n == 320 and scenario.planner.m == 32
    assert scenario.planner.diameter == 0.008 and scenario.planner.v_z == -6.0e-6
    assert scenario.planner.stop_fraction == 0.8 and scenario.planner.stop_level == 0.85
    assert "plane_fit" in default_scenario_yaml()


def test_file_then_overrides(tmp_path):
    path = tmp_path / "s.yaml"
    path.write_text("specimen: {kind: mouse, tilt_deg: 3}\nplanner: {plane_fit: false}\n")
    scenario = load_scenario(path, ["planner.v_z=-4e-6", "specimen.thickness_mm=[0.2, 0.4]"])
    assert scenario.specimen.kind == "mouse" and scenario.specimen.tilt_deg == 3.0
    assert scenario.planner.plane_fit is False and scenario.planner.v_z == -4e-6
    assert scenario.specimen.thickness_mm == [0.2, 0.4]
    assert scenario.planner.n == 320  # untouched keys keep their defaults


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("planner:\n  nn: 3\n", "s.yaml: unknown key 'planner.nn' (did you mean 'n'?)"),
        ("plannr: {}\n", "s.yaml: unknown key 'plannr' (did you mean 'planner'?)"),
        ("planner: {n: abc}\n", "s.yaml: key 'planner.n' expects an integer, got 'abc'"),
        ("planner: {n: 2.5}\n", "s.yaml: key 'planner.n' expects an integer, got 2.5"),
        ("planner: {plane_fit: 3}\n", "s.yaml: key 'planner.plane_fit' expects true or false"),
        ("specimen: {thickness_mm: [0.3, x]}\n", "key 'specimen.thickness_mm[1]' expects a number"),
        ("specimen: {kind: cat}\n", "key 'specimen.kind' expects one of egg, mouse, got 'cat'"),
        ("perception: {oracle_exponent: 0}\n",
         "key 'perception.oracle_exponent' expects a positive number, got 0"),
        ("planner: 3\n", "key 'planner' expects a mapping, got 3"),
        ("- 1\n", "the top level must be a mapping"),
        ("a: [\n", "not valid YAML (line"),
    ],
)
def test_file_errors_name_file_and_key(tmp_path, text, message):
    path = tmp_path / "s.yaml"
    path.write_text(text)
    with pytest.raises(ScenarioError) as error:
        load_scenario(path)
    assert message in str(error.value)
    assert str(path) in str(error.value) and "\n" not in str(error.value)


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("planner.nope=1", "--set planner.nope=1: unknown key 'planner.nope'"),
        ("planner.n=abc", "key 'planner.n' expects an integer, got 'abc'"),
        ("planner=3", "key 'planner' expects a mapping"),
        ("planner.n.x=3", "key 'planner.n' is not a section"),
        ("planner.n", "expected key.path=value"),
    ],
)
def test_override_errors(override, message):
    with pytest.raises(ScenarioError) as error:
        load_scenario(overrides=[override])
    assert message in str(error.value)


def test_missing_file():
    with pytest.raises(ScenarioError, match="nope.yaml: scenario file not found"):
        load_scenario("nope.yaml")


def test_cli_reports_scenario_errors_in_one_line_with_status_2(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("simulation: {max_time_s: soon}\n")
    result = subprocess.run(
        [sys.executable, "-m", "craniodrill.diagrams.cli", "simulate", "--scenario", str(path)],
        capture_output=True, text=True, check=False,
    )
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    expected = f"craniodrill: {path}: key 'simulation.max_time_s' expects a number, got 'soon'"
    assert lines == [expected]
    assert "Traceback" not in result.stderr


def test_mouse_gets_mouse_defaults_unless_set():
    mouse = load_scenario(overrides=["specimen.kind=mouse"])
    assert mouse.specimen.thickness_mm == [0.15, 0.45]
    assert 6.0 <= mouse.specimen.curvature_radius_mm <= 12.0
    own = load_scenario(overrides=["specimen.kind=mouse", "specimen.curvature_radius_mm=7"])
    assert own.specimen.curvature_radius_mm == 7.0
    assert load_scenario().specimen.thickness_mm == [0.30, 0.38]  # eggs keep theirs


def test_mouse_plane_waits_for_half_the_ring_unless_set(tmp_path):
    assert load_scenario().planner.plane_fit_min_arc == 1.0  # eggs: a radian
    mouse = load_scenario(overrides=["specimen.kind=mouse"])
    assert mouse.planner.plane_fit_min_arc == pytest.approx(np.pi)
    assert mouse.planner.v_z == load_scenario().planner.v_z  # the rest of the section stays
    own = load_scenario(overrides=["specimen.kind=mouse", "planner.plane_fit_min_arc=2"])
    assert own.planner.plane_fit_min_arc == 2.0
    path = tmp_path / "mouse.yaml"
    path.write_text("specimen:\n  kind: mouse\nplanner:\n  plane_fit_min_arc: 1.5\n")
    assert load_scenario(path).planner.plane_fit_min_arc == 1.5  # a file's own value stays


def test_mouse_stops_later_unless_set():
    assert load_scenario().planner.stop_fraction == 0.8  # eggs: the paper's 80 %
    assert load_scenario(overrides=["specimen.kind=mouse"]).planner.stop_fraction == 0.95
    own = load_scenario(overrides=["specimen.kind=mouse", "planner.stop_fraction=0.8"])
    assert own.planner.stop_fraction == 0.8


def test_plane_fit_touch_level_follows_the_estimate_unless_set():
    def level(*overrides: str) -> float:
        return touch_level_for(load_scenario(overrides=list(overrides)))

    # The oracle's exact zeros: the paper's c != 0. The image network's floor: 0.05.
    assert level("perception.mode=oracle") == 0.0
    assert level("perception.mode=image") == 0.05
    assert level("perception.mode=image_force") == 0.05
    assert level("perception.mode=image", "planner.plane_fit_touch_level=0.1") == 0.1
    assert level("perception.mode=oracle", "planner.plane_fit_touch_level=0") == 0.0


def test_plane_fit_max_residual_follows_the_estimate_unless_set():
    def bound(*overrides: str) -> float:
        return max_residual_for(load_scenario(overrides=list(overrides)))

    # The oracle and the image network: 10 um. The force's uneven lift: 25 um.
    assert bound("perception.mode=oracle") == 10e-6
    assert bound("perception.mode=image") == 10e-6
    assert bound("perception.mode=image_force", "planner.damper_estimate=fused") == 25e-6
    assert bound("perception.mode=image_force", "planner.plane_fit_max_residual=1e-5") == 1e-5
    assert bound("perception.mode=oracle", "planner.plane_fit_max_residual=0") == 0.0
    # Where the damper reads the image's bar, plane fitting sees the image's even descent.
    assert bound("perception.mode=image_force", "planner.damper_estimate=image") == 10e-6
    assert bound("perception.mode=image", "planner.damper_estimate=fused") == 10e-6
    # The defaults: eggs read the image's bar, mice the fused c.
    assert bound() == 10e-6 and bound("specimen.kind=mouse") == 25e-6


def test_the_damper_estimate_moves_the_planner_defaults_but_not_the_hold():
    image = load_scenario(overrides=["perception.mode=image_force",
                                     "planner.damper_estimate=image"])
    fused = load_scenario(overrides=["perception.mode=image_force",
                                     "planner.damper_estimate=fused"])
    assert damper_reads_image(image) and not damper_reads_image(fused)
    assert planning_mode(image) == "image" and planning_mode(fused) == "image_force"
    # The hold reads the force, whichever estimate the damper reads.
    assert breakthrough_ratio_for(image) == breakthrough_ratio_for(fused) == 0.5
    # Without the force there is only the image's estimate.
    only_image = load_scenario(overrides=["perception.mode=image",
                                          "planner.damper_estimate=image"])
    assert not damper_reads_image(only_image) and planning_mode(only_image) == "image"
    with pytest.raises(ScenarioError, match="planner.damper_estimate"):
        load_scenario(overrides=["planner.damper_estimate=force"])
