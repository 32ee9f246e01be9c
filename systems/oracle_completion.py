"""Oracle completion: ground truth sampled the way the camera would see it.

Stands in the diagram as ``image_completion`` when ``perception.mode: oracle`` (planner
and IK tests, and the closed loop before any network), with the same output port. It
reads the specimen's ground truth, which no other controller block may.

What the camera would see: the m points of the progress bar (every n/m-th trajectory
point), refreshed at the camera rate; points whose xy distance to the drill tip is below
``occlusion_radius`` are hidden under the drill and keep their last seen value; the
progress bar never decreases (paper Sec. III-A).

``exponent`` (force datasets only; 1 in every controller) reports ``truth ** exponent``
instead: above 1 it reads the middle of the scale low, below 1 high, and 0 and 1 stay
exact. A force dataset draws it per trial so that the planner's feed at a given truth,
``(1 - c) v_z``, differs between trials and the force network cannot learn the truth
from the feed alone (``diagrams/force_dataset.py``).
"""

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem


def progress_bar_indices(n: int, m: int) -> np.ndarray:
    """Indices of the m progress-bar points among the n trajectory points."""
    if n % m:
        raise ValueError(f"n = {n} must be a multiple of m = {m}")
    return np.arange(m) * (n // m)


def occluded(points_xy: np.ndarray, tip_xy: np.ndarray, radius: float) -> np.ndarray:
    """Which points lie under the drill (xy distance to the tip below ``radius``)."""
    return np.hypot(*(np.asarray(points_xy) - np.asarray(tip_xy)).T) < radius


def observe_progress(
    previous: np.ndarray, seen: np.ndarray, hidden: np.ndarray
) -> np.ndarray:
    """The progress bar after one frame: hidden points hold, the rest never decrease."""
    # np.clip(seen, 0, 1) (NaN stays NaN) without np.clip's per-call overhead.
    clipped = np.minimum(np.maximum(seen, 0.0), 1.0)
    return np.where(hidden, previous, np.maximum(previous, clipped))


class OracleCompletion(LeafSystem):
    """Ground-truth completion at the m progress-bar points, occluded like the camera.

    .. pydrake_system::

        name: image_completion
        input_ports:
        - completion_true
        - tip_pose
        output_ports:
        - c_image

    ``completion_true``: n, ground-truth c_i from the specimen. ``tip_pose``: abstract
    RigidTransform X_R_tip. ``c_image``: m, completion in [0, 1] at the progress-bar
    points, updated at ``rate_hz``.
    """

    def __init__(
        self,
        points_xy: np.ndarray,
        m: int,
        rate_hz: float,
        occlusion_radius: float,
        exponent: float = 1.0,
    ):
        super().__init__()
        if not exponent > 0:
            raise ValueError(f"perception.oracle_exponent must be positive, got {exponent}")
        self._exponent = float(exponent)
        n = len(points_xy)
        progress_bar_indices(n, m)  # refuses an n that is not a multiple of m
        # The same indices as a slice: sampling the truth with it copies nothing.
        self._bar = slice(0, n, n // m)
        bar_xy = np.asarray(points_xy, dtype=float)[self._bar]
        self._bar_x = bar_xy[:, 0].copy()  # m
        self._bar_y = bar_xy[:, 1].copy()  # m
        self._occlusion_radius = occlusion_radius
        self._truth = self.DeclareVectorInputPort("completion_true", n)
        self._tip_pose = self.DeclareAbstractInputPort(
            "tip_pose", AbstractValue.Make(RigidTransform())
        )
        self._state = self.DeclareDiscreteState(m)
        self.DeclarePeriodicDiscreteUpdateEvent(1.0 / rate_hz, 0.0, self._update)
        self.DeclareStateOutputPort("c_image", self._state)

    def _update(self, context, discrete_state) -> None:
        seen = self._truth.Eval(context)[self._bar]
        if self._exponent != 1.0:
            seen = np.maximum(seen, 0.0) ** self._exponent
        tip_x, tip_y, _ = self._tip_pose.Eval(context).translation().tolist()
        # occluded(bar points, tip xy, radius) on the stored coordinates.
        hidden = np.hypot(self._bar_x - tip_x, self._bar_y - tip_y) < self._occlusion_radius
        previous = context.get_discrete_state_vector().value()
        discrete_state.get_mutable_vector().SetFromVector(
            observe_progress(previous, seen, hidden)
        )
