"""The force publisher: the Raspberry Pi program between the clamp's force sensor and LCM.

The ThinNANO's six analog outputs (strain-gauge amplifier voltages) are read through
I2C analog input boards (TI ADS1115, 16 bit; two boards for six channels) with smbus2,
tared, multiplied by the sensor's calibration matrix (N and N m per volt, from its data
sheet), rotated into F_R, and published as ``lcmt_force_torque`` on ``FORCE_SENSOR`` at
128 samples a second, stamped with the Pi's wall clock (us since the epoch; keep it on
NTP with the controller).

    python -m craniodrill.hardware.force_publisher --config pi.yaml
    craniodrill force-publisher --config pi.yaml --source replay recorded.csv

``--source replay FILE`` publishes a recording instead (CSV with a header
``time_s,fx,fy,fz,tx,ty,tz`` in F_R, or an LCM log's FORCE_SENSOR messages) at its own
timing, for tests and bench use. The configuration (every key optional but
``calibration_matrix`` for the ADC source; see ``ForcePublisherConfig``)::

    bus: 1                          # /dev/i2c-1
    channels:                       # the six sensor outputs, in calibration order
      - {address: 0x48, input: 0}
      - {address: 0x48, input: 1}
      - {address: 0x48, input: 2}
      - {address: 0x48, input: 3}
      - {address: 0x49, input: 0}
      - {address: 0x49, input: 1}
    full_scale_v: 4.096             # ADS1115 PGA range
    data_rate_sps: 860              # per conversion; six conversions per sample
    sample_rate_hz: 128
    tare_samples: 256               # averaged at start-up with the clamp unloaded
    calibration_matrix: [[...6...] x 6]
    sensor_to_frame_rotation: [[1,0,0],[0,1,0],[0,0,1]]   # sensor axes in F_R
    lcm_url: "udpm://239.255.76.67:7667?ttl=1"
    channel: FORCE_SENSOR

This module imports no Drake systems (the Pi runs only this, the ``lcm`` package and
smbus2), only Drake's generated message type.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses as dc
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import lcm
import numpy as np
import yaml
from drake import lcmt_force_torque

FORCE_CHANNEL = "FORCE_SENSOR"

# ADS1115 registers and configuration fields (TI SBAS444, section 9.6).
ADS1115_CONVERSION, ADS1115_CONFIG = 0x00, 0x01
ADS1115_FULL_SCALE_V = {6.144: 0, 4.096: 1, 2.048: 2, 1.024: 3, 0.512: 4, 0.256: 5}
ADS1115_DATA_RATE_SPS = {8: 0, 16: 1, 32: 2, 64: 3, 128: 4, 250: 5, 475: 6, 860: 7}


class ForcePublisherError(ValueError):
    """Bad configuration or recording; the text names the file and key."""


@dc.dataclass
class AdcChannel:
    address: int = 0x48
    input: int = 0


@dc.dataclass
class ForcePublisherConfig:
    bus: int = 1
    channels: list[AdcChannel] = dc.field(default_factory=lambda: [
        AdcChannel(0x48, 0), AdcChannel(0x48, 1), AdcChannel(0x48, 2), AdcChannel(0x48, 3),
        AdcChannel(0x49, 0), AdcChannel(0x49, 1)])
    full_scale_v: float = 4.096
    data_rate_sps: int = 860
    sample_rate_hz: float = 128.0
    tare_samples: int = 256
    calibration_matrix: list[list[float]] = dc.field(default_factory=list)
    sensor_to_frame_rotation: list[list[float]] = dc.field(
        default_factory=lambda: np.eye(3).tolist())
    lcm_url: str = "udpm://239.255.76.67:7667?ttl=0"
    channel: str = FORCE_CHANNEL


def load_config(path: str | Path) -> ForcePublisherConfig:
    """The YAML configuration, checked; errors name the file and key."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError) as error:
        raise ForcePublisherError(f"{path}: {str(error).splitlines()[0]}") from None
    fields = {f.name for f in dc.fields(ForcePublisherConfig)}
    unknown = sorted(set(data) - fields)
    if unknown:
        raise ForcePublisherError(f"{path}: unknown key '{unknown[0]}' (have {sorted(fields)})")
    if "channels" in data:
        data["channels"] = [AdcChannel(**channel) for channel in data["channels"]]
    config = ForcePublisherConfig(**data)
    if config.full_scale_v not in ADS1115_FULL_SCALE_V:
        raise ForcePublisherError(f"{path}: full_scale_v {config.full_scale_v} is not one of "
                                  f"{sorted(ADS1115_FULL_SCALE_V)}")
    if config.data_rate_sps not in ADS1115_DATA_RATE_SPS:
        raise ForcePublisherError(f"{path}: data_rate_sps {config.data_rate_sps} is not one of "
                                  f"{sorted(ADS1115_DATA_RATE_SPS)}")
    if config.calibration_matrix and np.shape(config.calibration_matrix) != (
            6, len(config.channels)):
        raise ForcePublisherError(
            f"{path}: calibration_matrix must be 6 x {len(config.channels)} (one column per "
            f"channel), got {np.shape(config.calibration_matrix)}")
    rotation = np.asarray(config.sensor_to_frame_rotation, dtype=float)
    orthonormal = rotation.shape == (3, 3) and np.allclose(rotation @ rotation.T, np.eye(3),
                                                           atol=1e-6)
    if not orthonormal:
        raise ForcePublisherError(f"{path}: sensor_to_frame_rotation must be a 3 x 3 rotation")
    return config


def ads1115_config_word(analog_input: int, full_scale_v: float, data_rate_sps: int) -> int:
    """The 16-bit config register for one single-shot, single-ended conversion of
    ``analog_input`` (0-3) against GND, comparator off."""
    if not 0 <= analog_input <= 3:
        raise ForcePublisherError(f"channels: input {analog_input} is not 0-3")
    start = 1 << 15  # OS: begin a conversion
    mux = (0b100 | analog_input) << 12  # AINx vs GND
    gain = ADS1115_FULL_SCALE_V[full_scale_v] << 9
    single_shot = 1 << 8
    rate = ADS1115_DATA_RATE_SPS[data_rate_sps] << 5
    comparator_off = 0b11
    return start | mux | gain | single_shot | rate | comparator_off


def counts_to_volts(high: int, low: int, full_scale_v: float) -> float:
    """The conversion register's two bytes (big-endian two's complement) in volts."""
    raw = (high << 8) | low
    if raw & 0x8000:
        raw -= 1 << 16
    return raw * full_scale_v / 32768.0


def wrench_in_frame(volts: np.ndarray, tare_volts: np.ndarray, calibration: np.ndarray,
                    sensor_to_frame_rotation: np.ndarray) -> np.ndarray:
    """(fx, fy, fz, tx, ty, tz) in F_R from the channel voltages: tared, calibrated
    (calibration @ (v - tare)), then rotated from the sensor's axes into F_R."""
    wrench_S = np.asarray(calibration) @ (np.asarray(volts) - np.asarray(tare_volts))
    rotation = np.asarray(sensor_to_frame_rotation)
    return np.r_[rotation @ wrench_S[:3], rotation @ wrench_S[3:]]


def force_message(utime: int, wrench: np.ndarray) -> lcmt_force_torque:
    message = lcmt_force_torque()
    message.timestamp = int(utime)
    message.fx, message.fy, message.fz, message.tx, message.ty, message.tz = (
        float(v) for v in wrench)
    return message


class Ads1115Source:
    """Samples the six channels through smbus2, one single-shot conversion each."""

    def __init__(self, config: ForcePublisherConfig, bus=None):
        if not config.calibration_matrix:
            raise ForcePublisherError("calibration_matrix: required for the ADC source (from "
                                      "the sensor's calibration sheet)")
        if bus is None:
            from smbus2 import SMBus

            bus = SMBus(config.bus)
        self._bus, self._config = bus, config
        self._words = [ads1115_config_word(c.input, config.full_scale_v, config.data_rate_sps)
                       for c in config.channels]
        self._conversion_s = 1.0 / config.data_rate_sps
        self._calibration = np.asarray(config.calibration_matrix, dtype=float)
        self._rotation = np.asarray(config.sensor_to_frame_rotation, dtype=float)
        self.tare = np.zeros(len(config.channels))

    def read_volts(self) -> np.ndarray:
        volts = []
        for channel, word in zip(self._config.channels, self._words, strict=True):
            self._bus.write_i2c_block_data(channel.address, ADS1115_CONFIG,
                                           [word >> 8, word & 0xFF])
            time.sleep(self._conversion_s * 1.1)
            high, low = self._bus.read_i2c_block_data(channel.address, ADS1115_CONVERSION, 2)
            volts.append(counts_to_volts(high, low, self._config.full_scale_v))
        return np.array(volts)

    def take_tare(self, samples: int) -> None:
        self.tare = np.mean([self.read_volts() for _ in range(samples)], axis=0)

    def samples(self) -> Iterator[tuple[float, np.ndarray]]:
        period = 1.0 / self._config.sample_rate_hz
        next_time = time.monotonic()
        while True:
            volts = self.read_volts()
            yield time.time(), wrench_in_frame(volts, self.tare, self._calibration,
                                               self._rotation)
            next_time += period
            time.sleep(max(0.0, next_time - time.monotonic()))


def read_recording(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(times (k,) s from the first sample, wrenches (k, 6)) of a CSV or LCM-log recording."""
    path = Path(path)
    if not path.is_file():
        raise ForcePublisherError(f"{path}: recording not found")
    if path.suffix == ".csv":
        with path.open(newline="") as file:
            reader = csv.DictReader(file)
            needed = ["time_s", "fx", "fy", "fz", "tx", "ty", "tz"]
            missing = [key for key in needed if key not in (reader.fieldnames or [])]
            if missing:
                raise ForcePublisherError(f"{path}: no column '{missing[0]}' (need {needed})")
            rows = []
            for line, row in enumerate(reader, start=2):
                try:
                    rows.append([float(row[key]) for key in needed])
                except ValueError:
                    raise ForcePublisherError(f"{path}: line {line}: not a number") from None
        data = np.array(rows).reshape(-1, 7)
        return data[:, 0] - (data[0, 0] if len(data) else 0.0), data[:, 1:]
    log = lcm.EventLog(str(path), "r")
    times, wrenches = [], []
    try:
        for event in iter(log.read_next_event, None):
            if event.channel.startswith(FORCE_CHANNEL):
                message = lcmt_force_torque.decode(event.data)
                times.append(message.timestamp * 1e-6)
                wrenches.append([message.fx, message.fy, message.fz, message.tx, message.ty,
                                 message.tz])
    finally:
        log.close()
    if not times:
        raise ForcePublisherError(f"{path}: no {FORCE_CHANNEL} messages in the log")
    times = np.array(times)
    return times - times[0], np.array(wrenches)


class ReplaySource:
    """Replays a recording at its own timing (``speed`` x), once or looping."""

    def __init__(self, path: str | Path, speed: float = 1.0, loop: bool = False):
        self.times, self.wrenches = read_recording(path)
        self._speed, self._loop = speed, loop

    def samples(self) -> Iterator[tuple[float, np.ndarray]]:
        while True:
            start = time.monotonic()
            for t, wrench in zip(self.times, self.wrenches, strict=True):
                time.sleep(max(0.0, start + t / self._speed - time.monotonic()))
                yield time.time(), wrench
            if not self._loop:
                return


def publish(source, lc: lcm.LCM, channel: str, max_samples: int | None = None) -> int:
    """Publishes ``source``'s samples on ``channel``; returns how many."""
    count = 0
    for stamp, wrench in source.samples():
        lc.publish(channel, force_message(int(stamp * 1e6), wrench).encode())
        count += 1
        if max_samples is not None and count >= max_samples:
            break
    return count


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="force-publisher",
        description="Publish the clamp's force sensor on LCM (lcmt_force_torque).")
    parser.add_argument("--config", metavar="FILE", help="publisher YAML (see the docs)")
    parser.add_argument("--source", nargs="+", metavar=("adc|replay", "FILE"),
                        default=["adc"], help="adc (default), or: replay FILE")
    parser.add_argument("--lcm-url", metavar="URL", help="overrides the config's lcm_url")
    parser.add_argument("--speed", type=float, default=1.0, help="replay speed factor")
    parser.add_argument("--loop", action="store_true", help="replay: start again at the end")
    parser.add_argument("--max-samples", type=int, help="stop after this many samples")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = make_parser().parse_args(argv)
    try:
        config = load_config(args.config) if args.config else ForcePublisherConfig()
        kind = args.source[0]
        if kind == "replay":
            if len(args.source) != 2:
                raise ForcePublisherError("--source replay needs a FILE")
            source = ReplaySource(args.source[1], args.speed, args.loop)
        elif kind == "adc" and len(args.source) == 1:
            source = Ads1115Source(config)
            source.take_tare(config.tare_samples)
        else:
            raise ForcePublisherError(f"--source: '{' '.join(args.source)}' is not adc or "
                                      "replay FILE")
        lc = lcm.LCM(args.lcm_url or config.lcm_url)
        count = publish(source, lc, config.channel, args.max_samples)
    except ForcePublisherError as error:
        print(f"force-publisher: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 0
    print(f"force-publisher: published {count} samples on {config.channel}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
