"""The force sensor under the clamp (ThinNANO-like, 128 Hz), simulated.

The lab reads a ThinNANO force sensor through an I2C analog input board on a Raspberry
Pi at 128 samples per second (the paper). Each sample k at t_k = k / rate_hz is::

    f_k = Q( G f_true(t_k) + b_k + sigma_w w_k + v_k )

- ``G`` = I + calibration error: diagonal gain errors (std ``gain_error_std``) and
  axis crosstalk (std ``crosstalk_std``), drawn once from the seed.
- ``b_k``: bias, a per-axis Ornstein-Uhlenbeck drift (stationary std ``bias_drift_std``,
  time constant ``bias_drift_time_constant``) starting from a tare residual (std
  ``bias_initial_std``).
- ``w_k``: white noise, std ``noise_std`` per axis.
- ``v_k``: spindle vibration, sum over harmonics h of ``A_k * rel_h * sin(h theta_k +
  phase_h,axis)`` per axis, with seeded phases and axis weights; the spindle angle
  ``theta`` advances at ``spindle_rpm`` with a slowly wandering speed (relative OU
  jitter ``spindle_speed_jitter``, 1 s time constant). Sampling a 333 Hz vibration at
  128 Hz aliases it to a 51 Hz line (and its harmonics to their aliases), as on the
  real bench. The amplitude ``A_k = vibration_amplitude + vibration_contact_gain *
  |f_true|`` grows when the burr touches the specimen (the vibration reaches the clamp
  through the contact).
- ``Q``: the ADC, ``adc_bits`` bits over +-``full_scale`` N (step 2 full_scale /
  2^adc_bits), clipped at full scale when ``clip`` is on.

All random draws come from the seed: the calibration from one stream, and the per-sample
normals from chunks of 1024 samples, each drawn from (seed, chunk index), so a sample is
a pure function of the seed, its index and the state (contexts can be cloned and
replayed).
"""

import dataclasses as dc
import math

import numba
import numpy as np
from pydrake.systems.framework import Context, DiscreteValues, LeafSystem


@dc.dataclass
class ForceSensorConfig:
    rate_hz: float = 128.0  # sample rate, Hz
    seed: int = 0  # seeds every random draw of the sensor
    noise_std: float = 0.004  # white noise per axis and sample, N
    bias_initial_std: float = 0.01  # tare residual at the start, per axis, N
    bias_drift_std: float = 0.02  # stationary std of the bias drift (OU), per axis, N
    bias_drift_time_constant: float = 120.0  # correlation time of the bias drift, s
    gain_error_std: float = 0.02  # relative gain error per axis, 1
    crosstalk_std: float = 0.01  # relative crosstalk between axes, 1
    spindle_rpm: float = 20000.0  # drill spindle speed (MD1200 range; assumption), rev/min
    spindle_speed_jitter: float = 0.002  # relative std of the spindle speed wander, 1
    vibration_amplitude: float = 0.002  # spindle vibration at the clamp, burr in air, N
    vibration_contact_gain: float = 0.1  # extra vibration per newton of contact force, 1
    vibration_harmonics: list[float] = dc.field(
        default_factory=lambda: [1.0, 0.5, 0.25]
    )  # relative amplitude of spindle harmonics 1, 2, 3, ..., 1
    adc_bits: int = 16  # ADC resolution, bits
    full_scale: float = 10.0  # ADC range +-full_scale, N
    clip: bool = True  # clip at full scale (else the quantiser extends without limit)


# Discrete state layout.
FORCE = slice(0, 3)  # last sample, N
BIAS = slice(3, 6)  # bias drift, N
SPINDLE_ANGLE = 6  # spindle angle, rad (mod 2 pi)
SPEED_DEVIATION = 7  # relative spindle speed deviation, 1
SAMPLE_INDEX = 8  # samples taken so far
STATE_SIZE = 9

_NORMALS_PER_SAMPLE = 7  # white 3, bias 3, spindle speed 1
_CHUNK = 1024
_SPEED_TIME_CONSTANT = 1.0  # s


@numba.njit(cache=True, nogil=True, error_model="numpy")
def adc_code_value(value: float, bits: int, full_scale: float, clip: bool = True) -> float:
    """The ADC on one value: round to a step of 2 full_scale / 2^bits (N), half to even;
    clip to the signed range [-full_scale, full_scale - step] when ``clip``."""
    step = 2.0 * full_scale / 2**bits
    code = np.rint(value / step)
    if clip:
        code = min(max(code, -float(2 ** (bits - 1))), float(2 ** (bits - 1) - 1))
    return code * step


def quantize(value: np.ndarray, bits: int, full_scale: float, clip: bool = True) -> np.ndarray:
    """``adc_code_value`` on every element of ``value`` (N)."""
    values = np.asarray(value, dtype=float)
    return np.array(
        [adc_code_value(v, bits, full_scale, clip) for v in values.ravel().tolist()]
    ).reshape(values.shape)


class ForceSensorModel:
    """The sensor's math: seeded calibration and the sample recursion (no Drake)."""

    def __init__(self, config: ForceSensorConfig):
        self.config = config
        self.period = 1.0 / config.rate_hz
        rng = np.random.default_rng(np.random.SeedSequence([int(config.seed), 7919, 0]))
        gains = 1.0 + config.gain_error_std * rng.standard_normal(3)
        crosstalk = config.crosstalk_std * rng.standard_normal((3, 3))
        np.fill_diagonal(crosstalk, 0.0)
        self.gain_matrix = np.diag(gains) + crosstalk
        harmonics = len(config.vibration_harmonics)
        self.vibration_phases = rng.uniform(-np.pi, np.pi, (harmonics, 3))
        weights = np.abs(rng.normal(1.0, 0.3, 3))
        self.vibration_axis_weights = weights / np.sqrt(np.mean(weights**2))
        self.initial_bias = config.bias_initial_std * rng.standard_normal(3)
        self.initial_angle = float(rng.uniform(0.0, 2.0 * np.pi))
        self._bias_decay = math.exp(-self.period / config.bias_drift_time_constant)
        self._speed_decay = math.exp(-self.period / _SPEED_TIME_CONSTANT)
        self._chunk_index = -1
        self._chunk = np.zeros((_CHUNK, _NORMALS_PER_SAMPLE))
        # Per-sample constants of the recursion, computed once (sample() runs at 128 Hz).
        self._recursion = np.array([
            self._bias_decay,
            config.bias_drift_std * math.sqrt(1.0 - self._bias_decay**2),
            self._speed_decay,
            math.sqrt(1.0 - self._speed_decay**2),
            config.spindle_speed_jitter,
            config.spindle_rpm / 60.0,
            self.period,
            config.vibration_amplitude,
            config.vibration_contact_gain,
            config.noise_std,
        ])
        self._harmonic_relatives = np.asarray(config.vibration_harmonics, dtype=float)
        # Compile (or load from numba's cache) now: at the first sample of a real-time run
        # (the emulator's) a ~1 s compile would stall the sensor's stream.
        self.sample(np.zeros(3), self.initial_state())

    def initial_state(self) -> np.ndarray:
        state = np.zeros(STATE_SIZE)
        state[BIAS] = self.initial_bias
        state[SPINDLE_ANGLE] = self.initial_angle
        return state

    def normals(self, sample_index: int) -> np.ndarray:
        """The (7,) standard normals of sample ``sample_index`` (pure in seed and index)."""
        chunk, row = divmod(int(sample_index), _CHUNK)
        if chunk != self._chunk_index:
            seed = np.random.SeedSequence([int(self.config.seed), 7919, 1, chunk])
            self._chunk = np.random.default_rng(seed).standard_normal((_CHUNK, 7))
            self._chunk_index = chunk
        return self._chunk[row]

    def sample(self, force_true: np.ndarray, state: np.ndarray) -> np.ndarray:
        """One sample: the new state (its ``FORCE`` part is the measured force, N)."""
        # Writable copies (3 and 9 numbers): one compiled variant for every caller (Drake's
        # state views are read only, which numba compiles separately).
        x = np.array(state, dtype=float)
        index = round(float(x[SAMPLE_INDEX]))  # (a Python float rounds 20x faster than numpy's)
        return _sample(
            np.array(force_true, dtype=float), x, self.normals(index),
            self._recursion, self.gain_matrix, self.vibration_axis_weights,
            self._harmonic_relatives, self.vibration_phases, self.config.adc_bits,
            self.config.full_scale, self.config.clip,
        )


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _sample(  # noqa: PLR0913 (the sensor's constants, passed flat for the compiled code)
    force: np.ndarray,
    x: np.ndarray,
    normal: np.ndarray,
    recursion: np.ndarray,
    gain: np.ndarray,
    axis_weights: np.ndarray,
    relatives: np.ndarray,
    phases: np.ndarray,
    adc_bits: int,
    full_scale: float,
    clip: bool,
) -> np.ndarray:
    """``ForceSensorModel.sample``: the operations of the module docstring on the state
    ``x`` (STATE_SIZE,) with this sample's normals (7,). ``recursion``: the bias decay and
    innovation, the speed decay and innovation, the speed jitter, the spindle frequency
    (Hz), the period (s), the vibration amplitude (N) and contact gain (1)."""
    bias_decay, bias_innovation = recursion[0], recursion[1]
    speed_decay, speed_innovation, jitter = recursion[2], recursion[3], recursion[4]
    spindle_hz, period, amplitude0 = recursion[5], recursion[6], recursion[7]
    contact_gain, noise_std = recursion[8], recursion[9]
    new = np.empty(STATE_SIZE)
    for axis in range(3):
        new[3 + axis] = bias_decay * x[3 + axis] + bias_innovation * normal[3 + axis]
    deviation = speed_decay * x[SPEED_DEVIATION] + jitter * (speed_innovation * normal[6])
    angle = (x[SPINDLE_ANGLE] + 2.0 * math.pi * (spindle_hz * (1.0 + deviation)) * period) % (
        2.0 * math.pi
    )
    amplitude = amplitude0 + contact_gain * math.sqrt(
        force[0] * force[0] + force[1] * force[1] + force[2] * force[2]
    )
    for axis in range(3):
        vibration = 0.0
        for order in range(relatives.shape[0]):
            vibration += relatives[order] * math.sin((order + 1.0) * angle + phases[order, axis])
        measured = (
            (gain[axis, 0] * force[0] + gain[axis, 1] * force[1] + gain[axis, 2] * force[2])
            + new[3 + axis]
            + noise_std * normal[axis]
            + amplitude * axis_weights[axis] * vibration
        )
        new[axis] = adc_code_value(measured, adc_bits, full_scale, clip)
    new[SPINDLE_ANGLE] = angle
    new[SPEED_DEVIATION] = deviation
    new[SAMPLE_INDEX] = x[SAMPLE_INDEX] + 1.0
    return new


class ForceSensor(LeafSystem):
    """The simulated force sensor under the clamp: true reaction force in, samples out.

    .. pydrake_system::

        name: force_sensor
        input_ports:
        - reaction_force
        output_ports:
        - force

    - ``reaction_force`` (3, N): the true force on the specimen in F_R (``specimen``).
    - ``force`` (3, N): the measured force on the specimen in F_R, the last sample held
      between samples (zero-order hold; zero before the first sample at t = 0).

    A periodic discrete update at ``rate_hz`` takes each sample (``ForceSensorModel``).
    """

    def __init__(self, config: ForceSensorConfig):
        super().__init__()
        self.model = ForceSensorModel(config)
        self._reaction = self.DeclareVectorInputPort("reaction_force", 3)
        self._state_index = self.DeclareDiscreteState(self.model.initial_state())
        self.DeclarePeriodicDiscreteUpdateEvent(self.model.period, 0.0, self._update)
        self.DeclareVectorOutputPort(
            "force",
            3,
            lambda context, output: output.SetFromVector(
                context.get_discrete_state(self._state_index).value()[FORCE]
            ),
            {self.xd_ticket()},
        )

    def _update(self, context: Context, discrete_state: DiscreteValues) -> None:
        state = context.get_discrete_state(self._state_index).value()
        new_state = self.model.sample(self._reaction.Eval(context), state)
        discrete_state.set_value(self._state_index, new_state)
