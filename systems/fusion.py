"""Fusion of image and force completion (paper Sec. III-C, eq. c = w1⊙c_image + w2⊙c_force).

``c_image`` (m points) is up-sampled to the n trajectory points by periodic linear
interpolation along the circle. ``c_force`` (K future values, one per trajectory point
ahead of the drill: 320 points per 16 s turn at 20 Hz is one sample per point) is placed
at the K indices ahead of the drill's current index, with weights
``w2 = acc(k / f) / 100`` there (acc from the force network's own evaluation, read from
its weights' metadata) and 0 elsewhere; ``w1 = 1 - w2``. The result is clipped to
[0, 1] and never decreases over time.

That running maximum has a consequence: a point is in the force window a quarter of the
time, and outside it c is the image's reading, so c can never fall below the image. The
force can lift an image that reads low but never correct one that reads high, and the
maximum also keeps the highest of the ~80 noisy predictions a point sees a pass. With
``memory_s`` > 0 the block uses ``fuse_with_memory`` instead: each point keeps the
force's correction of the image (smoothed with that time constant) between passes, and
c is the running maximum of image + correction (``perception.fusion_memory_s``; 0, the
default, is the paper's rule as above).
"""

import numpy as np
from pydrake.systems.framework import LeafSystem


def upsample_periodic(values: np.ndarray, n: int) -> np.ndarray:
    """Periodic linear interpolation of m evenly spaced values (the first at index 0) to
    n evenly spaced points."""
    values = np.asarray(values, dtype=float)
    return _interpolate(values, _upsampling(len(values), n))


def _interpolate(values: np.ndarray, upsampling: tuple) -> np.ndarray:
    """``values`` at the n points of an ``_upsampling`` plan."""
    left, right, left_weight, right_weight = upsampling
    return left_weight * values[left] + right_weight * values[right]


def _upsampling(m: int, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``upsample_periodic``'s neighbour indices (left, right) and their weights
    (1 - fraction, fraction), n each: they depend on m and n only."""
    position = np.arange(n) * m / n
    left = np.floor(position).astype(int) % m
    right = (left + 1) % m
    fraction = position - np.floor(position)
    return left, right, 1.0 - fraction, fraction


def force_weights(k: int, f: float, a: float, b: float) -> np.ndarray:
    """w2 for the K force predictions: acc(Δt_i) / 100 with acc(Δt) = a Δt + b (%) and
    Δt_i = i / f, i = 0..K-1, clipped to [0, 1].

    Δt_i is where the force network's own evaluation puts output i on its accuracy curve
    (``perception.force_lstm.accuracy_curve``: output i, the value i + 1 samples ahead,
    at Δt = i / f, so that Δt = 0 is the paper's acc(0)), which the line a, b was fitted
    to: each output is weighted by its own measured accuracy.
    """
    dt = np.arange(k) / f
    return np.clip((a * dt + b) / 100.0, 0.0, 1.0)


def fuse(
    c_image_n: np.ndarray,
    c_force: np.ndarray | None,
    drill_index: int,
    w2_force: np.ndarray | None,
    force_ceiling: float = np.inf,
) -> np.ndarray:
    """c = w1⊙c_image + w2⊙c_force over the n points; c_force applies at the K indices
    following ``drill_index`` (cyclically), w1 = 1 - w2. Clipped to [0, 1].

    ``force_ceiling``: c_force is read as at most this (``Fusion``'s docstring); inf
    leaves it as it is (the paper's rule)."""
    c = np.array(c_image_n, dtype=float)
    if c_force is not None and len(c_force):
        n = len(c)
        indices = (drill_index + 1 + np.arange(len(c_force))) % n
        w2 = np.asarray(w2_force)
        c[indices] = (1.0 - w2) * c[indices] + w2 * np.minimum(c_force, force_ceiling)
    # np.clip(c, 0, 1) (NaN stays NaN) without np.clip's per-call overhead.
    return np.minimum(np.maximum(c, 0.0), 1.0)


def fuse_with_memory(
    c_image_n: np.ndarray,
    c_force: np.ndarray | None,
    drill_index: int,
    w2_force: np.ndarray | None,
    correction: np.ndarray,
    blend: float,
    blind_level: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Fusion that remembers what the force said: (estimate, new correction).

    Each point keeps a correction of the image: where force predictions apply (the K
    indices after ``drill_index``), it moves by ``blend`` (0, 1] towards the paper's
    mixture minus the image, w2 (c_force - c_image); elsewhere it stays. The estimate is
    c_image + correction, clipped to [0, 1]. With ``blend`` 1 and inside the window this
    is ``fuse``; points no prediction ever reached have no correction, so there it is
    c_image. The running maximum over such estimates stays close to the truth where
    ``fuse``'s does not: outside the window ``fuse`` returns the raw image, so c could
    never fall below it (module docstring).

    ``blind_level``: a prediction at or above it may raise the image but never lower it
    (its target correction is at least 0): there the force no longer discriminates
    completion (``perception.force_lstm.force_blind_level``), and a network that
    regresses to the mean would pull points that are through below 1."""
    correction = np.array(correction, dtype=float)
    c_image_n = np.asarray(c_image_n, dtype=float)
    if c_force is not None and len(c_force):
        n = len(c_image_n)
        indices = (drill_index + 1 + np.arange(len(c_force))) % n
        c_force = np.asarray(c_force, dtype=float)
        target = np.asarray(w2_force) * (c_force - c_image_n[indices])
        target = np.where(c_force >= blind_level, np.maximum(target, 0.0), target)
        correction[indices] += blend * (target - correction[indices])
    estimate = c_image_n + correction
    return np.minimum(np.maximum(estimate, 0.0), 1.0), correction


def drill_index_of(tip_xy: np.ndarray, center: np.ndarray, n: int) -> int:
    """The trajectory point nearest to the drill (by angle about the circle centre)."""
    phi = np.arctan2(tip_xy[1] - center[1], tip_xy[0] - center[0])
    return int(np.round((phi + np.pi) * n / (2.0 * np.pi))) % n


class Fusion(LeafSystem):
    """Fuses image (and optionally force) completion into c for the n trajectory points.

    .. pydrake_system::

        name: fusion
        input_ports:
        - c_image
        - c_force (only with force)
        - c_force_valid (only with force)
        - drill_index (only with force)
        output_ports:
        - c

    ``c_image``: m, in [0, 1]. ``c_force``: K, in [0, 1]. ``c_force_valid``: 1; while it
    is below 0.5 (the force network has no full window yet) c is image-only.
    ``drill_index``: 1, the trajectory index under the drill when ``c_force`` was made.
    ``c``: n, in [0, 1], never decreasing; updated periodically at ``rate_hz``, first at
    ``offset_s``. ``memory_s`` (s): 0 for the paper's rule, > 0 for the correction
    carried between passes (module docstring); ``blind_level``: there, force
    predictions at or above it only raise the image (``fuse_with_memory``).

    ``force_ceiling`` (paper's rule only): force predictions are read as at most this,
    the force network's blind level (``perception.fusion_force_ceiling``). Above that
    completion the force looks the same at every level (``force_blind_level``), so a
    prediction of 0.95 there says no more than one of the blind level: the force may lift
    an image that reads low up to it, and only the image can say a point is further cut.
    Without it a mouse network that regresses to the mean in its blind range (0.8 to 1)
    lifted points of truth 0.6-0.8 to 0.89-0.94, and the stop came early.
    """

    def __init__(
        self,
        n: int,
        m: int,
        rate_hz: float,
        force_window: int = 0,
        force_weights_k: np.ndarray | None = None,
        memory_s: float = 0.0,
        blind_level: float = 1.0,
        offset_s: float = 0.0,
        force_ceiling: float = np.inf,
    ):
        super().__init__()
        self._n = n
        # memory_s > 0: ``fuse_with_memory``, the correction following the mixture with
        # this time constant; 0: ``fuse`` (the paper's mixture, no memory).
        self._blend = 1.0 - np.exp(-1.0 / (rate_hz * memory_s)) if memory_s > 0 else 0.0
        # The up-sampling from m to n points is fixed: its indices and weights once.
        self._upsampling = _upsampling(m, n)
        self._blind_level = float(blind_level)
        self._force_ceiling = float(force_ceiling)
        self._c_image = self.DeclareVectorInputPort("c_image", m)
        self._use_force = force_window > 0
        if self._use_force:
            self._c_force = self.DeclareVectorInputPort("c_force", force_window)
            self._c_force_valid = self.DeclareVectorInputPort("c_force_valid", 1)
            self._drill_index = self.DeclareVectorInputPort("drill_index", 1)
            self._w2 = np.asarray(force_weights_k, dtype=float)
        self._state = self.DeclareDiscreteState(n)
        self._correction = self.DeclareDiscreteState(n) if self._blend > 0 else None
        self.DeclarePeriodicDiscreteUpdateEvent(1.0 / rate_hz, offset_s, self._update)
        self.DeclareStateOutputPort("c", self._state)

    def _update(self, context, discrete_state) -> None:
        c_image_n = _interpolate(self._c_image.Eval(context), self._upsampling)
        c_force = drill_index = None
        if self._use_force and self._c_force_valid.Eval(context)[0] >= 0.5:
            c_force = self._c_force.Eval(context)
            drill_index = int(self._drill_index.Eval(context)[0])
        w2 = self._w2 if self._use_force else None
        if self._correction is None:
            fused = fuse(c_image_n, c_force, drill_index or 0, w2, self._force_ceiling)
        else:
            fused, correction = fuse_with_memory(
                c_image_n, c_force, drill_index or 0, w2,
                context.get_discrete_state(self._correction).value(), self._blend,
                self._blind_level,
            )
            discrete_state.get_mutable_vector(self._correction).SetFromVector(correction)
        previous = context.get_discrete_state(self._state).value()
        discrete_state.get_mutable_vector(self._state).SetFromVector(
            np.maximum(previous, fused)
        )
