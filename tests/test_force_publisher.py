"""The Raspberry Pi force publisher: the ADS1115 protocol and arithmetic on hand-made
cases, and the replay source publishing over real LCM (memq://)."""

from __future__ import annotations

import lcm
import numpy as np
import pytest
from drake import lcmt_force_torque

from craniodrill.hardware.force_publisher import (
    ADS1115_CONFIG,
    ADS1115_CONVERSION,
    Ads1115Source,
    ForcePublisherConfig,
    ForcePublisherError,
    ReplaySource,
    ads1115_config_word,
    counts_to_volts,
    load_config,
    main,
    publish,
    wrench_in_frame,
)


def test_ads1115_config_word_matches_the_data_sheet():
    # AIN0 vs GND, +-4.096 V, single shot, 128 SPS, comparator off: the data sheet's 0xC383.
    assert ads1115_config_word(0, 4.096, 128) == 0xC383
    assert ads1115_config_word(3, 2.048, 860) == 0xF5E3
    with pytest.raises(ForcePublisherError, match="input 4"):
        ads1115_config_word(4, 4.096, 128)


def test_counts_to_volts_is_twos_complement():
    assert counts_to_volts(0x7F, 0xFF, 4.096) == pytest.approx(4.096 * 32767 / 32768)
    assert counts_to_volts(0x80, 0x00, 4.096) == -4.096
    assert counts_to_volts(0xFF, 0xFF, 4.096) == pytest.approx(-4.096 / 32768)
    assert counts_to_volts(0x00, 0x00, 4.096) == 0.0


def test_wrench_is_tared_calibrated_and_rotated():
    calibration = np.diag([10.0, 20.0, 30.0, 1.0, 2.0, 3.0])
    rotation = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 90 deg about z
    volts = np.array([0.6, 0.5, 0.1, 0.0, 0.0, 0.2])
    tare = np.array([0.5, 0.5, 0.5, 0.0, 0.0, 0.0])
    wrench = wrench_in_frame(volts, tare, calibration, rotation)
    # Sensor frame: F = (1, 0, -12), tau = (0, 0, 0.6); F_R: x_R = -y_S, y_R = x_S.
    np.testing.assert_allclose(wrench, [0.0, 1.0, -12.0, 0.0, 0.0, 0.6], atol=1e-12)


class Ads1115Registers:
    """Two ADS1115 chips at register level: a conversion reads the voltage of the input
    the last config write selected."""

    def __init__(self, volts: dict[tuple[int, int], float]):
        self.volts, self.selected, self.writes = volts, {}, []

    def write_i2c_block_data(self, address, register, data):
        assert register == ADS1115_CONFIG and len(data) == 2
        word = (data[0] << 8) | data[1]
        self.writes.append((address, word))
        self.selected[address] = (word >> 12) & 0b11

    def read_i2c_block_data(self, address, register, length):
        assert register == ADS1115_CONVERSION and length == 2
        raw = round(self.volts[address, self.selected[address]] / 4.096 * 32768) & 0xFFFF
        return [raw >> 8, raw & 0xFF]


def test_adc_source_reads_each_channel_and_tares():
    config = ForcePublisherConfig(calibration_matrix=np.eye(6).tolist(), data_rate_sps=860)
    volts = {(0x48, i): 0.1 * (i + 1) for i in range(4)} | {(0x49, 0): -0.5, (0x49, 1): 1.0}
    bus = Ads1115Registers(volts)
    source = Ads1115Source(config, bus=bus)
    np.testing.assert_allclose(source.read_volts(), [0.1, 0.2, 0.3, 0.4, -0.5, 1.0], atol=2e-4)
    assert [address for address, _ in bus.writes] == [0x48] * 4 + [0x49] * 2
    source.take_tare(2)
    bus.volts[0x48, 2] += 0.25  # a load on channel 2
    _, wrench = next(source.samples())
    np.testing.assert_allclose(wrench, [0, 0, 0.25, 0, 0, 0], atol=3e-4)


def test_config_errors_name_the_file_and_key(tmp_path):
    path = tmp_path / "pi.yaml"
    path.write_text("bus: 1\nsample_hz: 128\n")
    with pytest.raises(ForcePublisherError, match=r"pi.yaml: unknown key 'sample_hz'"):
        load_config(path)
    path.write_text("calibration_matrix: [[1, 2], [3, 4]]\n")
    with pytest.raises(ForcePublisherError, match=r"pi.yaml: calibration_matrix must be 6 x 6"):
        load_config(path)
    assert main(["--config", str(path)]) == 2


def test_replay_publishes_the_recording_over_lcm(tmp_path):
    recording = tmp_path / "bench.csv"
    times = np.arange(40) / 128.0
    rows = ["time_s,fx,fy,fz,tx,ty,tz"] + [
        f"{100.0 + t},{0.01 * k},0,{-0.2 - 0.001 * k},0,0,0" for k, t in enumerate(times)]
    recording.write_text("\n".join(rows) + "\n")
    lc = lcm.LCM("memq://")
    received = []
    lc.subscribe("FORCE_SENSOR", lambda channel, data: received.append(
        lcmt_force_torque.decode(data)))
    assert publish(ReplaySource(recording, speed=20.0), lc, "FORCE_SENSOR") == 40
    while lc.handle_timeout(0) > 0:
        pass
    assert len(received) == 40
    np.testing.assert_allclose([m.fz for m in received], -0.2 - 0.001 * np.arange(40))
    stamps = np.array([m.timestamp for m in received]) * 1e-6
    assert np.all(np.diff(stamps) > 0)
    assert stamps[-1] - stamps[0] == pytest.approx(times[-1] / 20.0, abs=0.05)


def test_replay_of_a_bad_recording_names_the_column(tmp_path):
    recording = tmp_path / "bad.csv"
    recording.write_text("time_s,fx,fy\n0,1,2\n")
    with pytest.raises(ForcePublisherError, match=r"bad.csv: no column 'fz'"):
        ReplaySource(recording)
