"""Seeded sweeps: every seed makes a specimen the model accepts; summaries count right."""

import pytest

from craniodrill.diagrams.scenario import load_scenario
from craniodrill.diagrams.sweep import seeded_overrides, summarize
from craniodrill.diagrams.world import make_specimen_model


@pytest.mark.parametrize("kind", ["egg", "mouse"])
def test_every_seed_makes_a_valid_specimen_in_the_design_ranges(kind):
    for seed in range(12):
        scenario = load_scenario(overrides=seeded_overrides(kind, seed))
        specimen = scenario.specimen
        assert specimen.kind == kind and specimen.seed == seed
        low, high = specimen.thickness_mm
        if kind == "egg":
            assert 0.0 <= specimen.tilt_deg <= 15.0
            assert 20.0 <= specimen.curvature_radius_mm <= 30.0
            assert 0.28 <= low < high <= 0.40
        else:
            assert 6.0 <= specimen.curvature_radius_mm <= 12.0
            assert 0.15 <= low < high <= 0.45
        make_specimen_model(scenario)  # raises on a specimen the model refuses
    assert seeded_overrides(kind, 3) == seeded_overrides(kind, 3)


def test_summary_rates_and_errors():
    results = [
        {"outcome": "success", "success": True, "drilling_time_s": 120.0, "realtime_factor": 2.0},
        {"outcome": "success", "success": True, "drilling_time_s": 240.0, "realtime_factor": 4.0},
        {"outcome": "over_drill_model", "success": False, "drilling_time_s": 300.0,
         "realtime_factor": 3.0},
        {"outcome": "error", "success": False, "drilling_time_s": None, "realtime_factor": None},
    ]
    summary = summarize(results)
    assert summary["n"] == 4 and summary["success_rate"] == 0.5
    assert summary["over_drill_model_rate"] == 0.25 and summary["errors"] == 1
    assert summary["mean_time_min"] == pytest.approx(3.0)
    assert summary["mean_realtime_factor"] == pytest.approx(3.0)
