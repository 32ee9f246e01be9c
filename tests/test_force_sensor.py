"""The simulated force sensor: zero-order hold at 128 Hz, noise, drift, vibration, ADC."""

import dataclasses as dc

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from craniodrill.systems.force_sensor import (
    FORCE,
    ForceSensor,
    ForceSensorConfig,
    ForceSensorModel,
    quantize,
)

QUIET = ForceSensorConfig(
    noise_std=0.0,
    bias_initial_std=0.0,
    bias_drift_std=0.0,
    gain_error_std=0.0,
    crosstalk_std=0.0,
    spindle_speed_jitter=0.0,
    vibration_amplitude=0.0,
    vibration_contact_gain=0.0,
    adc_bits=24,
)


def samples(config: ForceSensorConfig, force, count: int) -> np.ndarray:
    model = ForceSensorModel(config)
    state = model.initial_state()
    out = np.empty((count, 3))
    for k in range(count):
        state = model.sample(force, state)
        out[k] = state[FORCE]
    return out


def test_quantize_rounds_to_steps_and_clips():
    step = 2.0 / 2**8  # 8 bits over +-1 N
    values = quantize(np.array([0.0, 0.3 * step, 0.6 * step, -2.4 * step, 5.0, -5.0]), 8, 1.0)
    np.testing.assert_allclose(values, [0.0, 0.0, step, -2 * step, 1.0 - step, -1.0], atol=0)
    assert quantize(np.array([5.0]), 8, 1.0, clip=False)[0] == pytest.approx(5.0, abs=step)


def test_a_quiet_sensor_reads_the_true_force():
    out = samples(QUIET, [0.1, -0.2, -0.5], 10)
    np.testing.assert_allclose(out, np.tile([0.1, -0.2, -0.5], (10, 1)), atol=2e-6)


def test_white_noise_statistics():
    config = dc.replace(QUIET, noise_std=0.004)
    out = samples(config, [0.0, 0.0, -0.3], 20000)
    assert np.abs(out.mean(axis=0) - [0.0, 0.0, -0.3]).max() < 3e-4
    np.testing.assert_allclose(out.std(axis=0), 0.004, rtol=0.05)
    # White: neighbouring samples uncorrelated.
    lag1 = np.corrcoef(out[:-1, 2], out[1:, 2])[0, 1]
    assert abs(lag1) < 0.05


def test_bias_drift_wanders_with_its_stationary_spread():
    config = dc.replace(
        QUIET, bias_initial_std=0.02, bias_drift_std=0.02, bias_drift_time_constant=1.0
    )
    out = samples(config, [0.0, 0.0, 0.0], 20000)  # 156 s: ~156 correlation times
    np.testing.assert_allclose(out.std(axis=0), 0.02, rtol=0.2)
    lag1 = np.corrcoef(out[:-1, 0], out[1:, 0])[0, 1]
    assert lag1 == pytest.approx(np.exp(-1.0 / 128.0), abs=0.02)  # slowly wandering


def test_spindle_vibration_aliases_and_grows_with_contact():
    config = dc.replace(
        QUIET, spindle_rpm=20000.0, vibration_amplitude=0.01, vibration_harmonics=[1.0]
    )
    out = samples(config, [0.0, 0.0, 0.0], 4096)
    spectrum = np.abs(np.fft.rfft(out[:, 2] - out[:, 2].mean()))
    frequencies = np.fft.rfftfreq(4096, 1.0 / 128.0)
    alias = abs(20000.0 / 60.0 - 3 * 128.0)  # 333.3 Hz sampled at 128 Hz -> 50.7 Hz
    assert frequencies[np.argmax(spectrum)] == pytest.approx(alias, abs=0.05)
    loaded = samples(dc.replace(config, vibration_contact_gain=0.1), [0.0, 0.0, -1.0], 4096)
    assert (loaded[:, 2] + 1.0).std() > 5 * out[:, 2].std()


def test_quantisation_step_is_visible():
    config = dc.replace(QUIET, noise_std=0.02, adc_bits=8, full_scale=1.0)
    out = samples(config, [0.0, 0.0, -0.3], 500)
    step = 2.0 / 2**8
    np.testing.assert_allclose(out / step, np.round(out / step), atol=1e-9)
    levels = np.unique(np.round(out[:, 2] / step))
    assert 5 < len(levels) < 40
    assert np.min(np.diff(np.unique(out[:, 2]))) == pytest.approx(step)


def test_clipping_at_full_scale():
    out = samples(dc.replace(QUIET, full_scale=10.0, adc_bits=16), [0.0, 20.0, -20.0], 3)
    step = 20.0 / 2**16
    np.testing.assert_allclose(out[:, 1], 10.0 - step)
    np.testing.assert_allclose(out[:, 2], -10.0)


def test_seeded_reproducibility():
    config = ForceSensorConfig(seed=3)
    first = samples(config, [0.05, 0.0, -0.4], 2100)  # crosses two noise chunks
    again = samples(config, [0.05, 0.0, -0.4], 2100)
    other = samples(ForceSensorConfig(seed=4), [0.05, 0.0, -0.4], 2100)
    np.testing.assert_array_equal(first, again)
    assert not np.allclose(first, other)
    model = ForceSensorModel(config)
    np.testing.assert_array_equal(model.normals(1500), ForceSensorModel(config).normals(1500))


def test_leaf_system_holds_each_sample_for_one_period():
    config = ForceSensorConfig(seed=1)
    builder = DiagramBuilder()
    sensor = builder.AddNamedSystem("force_sensor", ForceSensor(config))
    builder.ExportInput(sensor.GetInputPort("reaction_force"), "reaction_force")
    builder.ExportOutput(sensor.GetOutputPort("force"), "force")
    diagram = builder.Build()
    assert not sensor.HasDirectFeedthrough(0, 0)  # a sampled, held output
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    true_force = np.array([0.02, -0.01, -0.4])
    diagram.get_input_port(0).FixValue(context, true_force)
    simulator.Initialize()
    period = 1.0 / 128.0
    held = []
    for k in range(20):
        # Two looks inside each sample period (off the sample instants).
        simulator.AdvanceTo((k + 0.25) * period)
        early = diagram.get_output_port(0).Eval(context).copy()
        simulator.AdvanceTo((k + 0.75) * period)
        late = diagram.get_output_port(0).Eval(context).copy()
        np.testing.assert_array_equal(early, late)  # held between samples
        held.append(late)
    held = np.array(held)
    assert np.all(np.any(np.diff(held, axis=0) != 0.0, axis=1))  # a new sample each period
    np.testing.assert_array_equal(held, samples(config, true_force, 20))  # the model's samples
    assert np.abs(held - true_force).max() < 0.1
