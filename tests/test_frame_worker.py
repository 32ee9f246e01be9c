"""The image network in a child process (perception/frame_worker.py): the same
predictions as in process, bit for bit; a frame other than the one submitted is not
answered; a dead worker leaves the trial to the in-process network; and in a stepped
trial the block's estimates are those of the in-process network, frame for frame."""

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw

from craniodrill.diagrams.scenario import load_scenario
from craniodrill.diagrams.trial import SIGNAL_LOG, run_trial
from craniodrill.hardware.log_reader import read_signal_log
from craniodrill.models import MODELS_DIR
from craniodrill.perception.frame_worker import FramePredictorProcess
from craniodrill.perception.image_net import predict
from craniodrill.perception.image_training import load_image_net
from craniodrill.systems.camera import CameraModel
from craniodrill.systems.image_completion import ImageCompletion
from craniodrill.systems.specimen import SpecimenConfig, SpecimenModel

WEIGHTS = MODELS_DIR / "image_net_egg.pt"


def _tip_over(model: SpecimenModel, phi: float, depth_fraction: float) -> RigidTransform:
    x, y = model.center + model.circle_radius * np.array([np.cos(phi), np.sin(phi)])
    column = int(round((phi + np.pi) / model.angle_step)) % model.n_angular
    top = model.top0[model.middle_row, column]
    z = top - depth_fraction * model.vertical_thickness[model.middle_row, column]
    return RigidTransform(RollPitchYaw(np.pi, 0.0, 0.0), [x, y, z])


@pytest.fixture(scope="module")
def frames() -> list[np.ndarray]:
    """Frames of an egg with a groove that deepens round the circle to through, the drill
    at three places on it (rendered by the project's camera model)."""
    model = SpecimenModel(SpecimenConfig(kind="egg", seed=0))
    camera = CameraModel(model)
    state = model.initial_state()
    for phi in np.linspace(-np.pi, np.pi, 400, endpoint=False):
        pose = _tip_over(model, phi, min(1.1 * (phi + np.pi) / (2 * np.pi), 1.0))
        for _ in range(3):
            model.step(pose.translation(), pose.rotation().matrix()[:, 2], 0.05, state)
    return [camera.render(state, _tip_over(model, phi, -0.5), 10.0 * k).rgb
            for k, phi in enumerate((-2.0, 0.5, 2.5))]


@pytest.fixture(scope="module")
def worker():
    process = FramePredictorProcess(WEIGHTS, (640, 480), threads=1)
    yield process
    process.close()


def test_the_worker_answers_exactly_what_the_network_answers_in_process(frames, worker):
    model = load_image_net(WEIGHTS, fuse=True)
    import torch

    torch.set_num_threads(1)
    seen_groove = False
    for frame in frames:
        worker.submit(frame)
        answer = worker.take(frame)
        here = predict(model, frame)
        assert answer is not None
        assert answer.score == here.score
        assert (answer.box_px is None) == (here.box_px is None)
        if here.box_px is not None:
            np.testing.assert_array_equal(answer.box_px, here.box_px)
        np.testing.assert_array_equal(answer.completion_full, here.completion_full)
        np.testing.assert_array_equal(answer.drill_full, here.drill_full)
        seen_groove |= here.box_px is not None and here.completion_full.max() > 0.5
    assert seen_groove  # the frames show what the network is for, not blank shell


def test_only_the_frame_submitted_is_answered(frames, worker):
    assert worker.take(frames[0]) is None  # nothing in flight
    worker.submit(frames[0])
    assert worker.take(frames[1]) is None  # another frame: the caller predicts itself
    worker.submit(frames[0])
    worker.submit(frames[1])  # the first answer, never taken, is dropped
    assert worker.take(frames[1]) is not None
    worker.submit(frames[2])
    assert worker.take(frames[2].copy()) is not None  # equal content counts


def test_a_dead_worker_says_so_once_and_answers_nothing(frames, capsys):
    process = FramePredictorProcess(WEIGHTS, (640, 480), threads=1)
    try:
        process.submit(frames[0])
        assert process.take(frames[0]) is not None
        process._process.kill()
        process._process.wait()
        process.submit(frames[1])
        assert process.take(frames[1]) is None
        assert process.failed
        process.submit(frames[2])
        assert process.take(frames[2]) is None
        message = capsys.readouterr().err
        assert message.count("worker process ended") == 1
    finally:
        process.close()


def test_the_worker_removes_its_buffers_when_its_parent_goes(frames):
    process = FramePredictorProcess(WEIGHTS, (640, 480), threads=1)
    folder = process._folder
    try:
        process.submit(frames[0])
        assert process.take(frames[0]) is not None
        assert folder.is_dir()
        process._process.stdin.close()  # what the child sees when its parent is killed
        assert process._process.wait(timeout=60) == 0
        assert not folder.exists()
    finally:
        process.close()


def _block_on_a_still_frame(frame: np.ndarray, worker: bool):
    """The image_completion block (shipped egg network) fed one frame, in a simulator."""
    from pydrake.common.value import AbstractValue
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import ConstantValueSource

    from craniodrill.diagrams.controller import make_image_completion

    builder = DiagramBuilder()
    block = builder.AddSystem(make_image_completion(
        load_scenario(overrides=["perception.mode=image"]), worker=worker))
    source = builder.AddSystem(ConstantValueSource(AbstractValue.Make(frame)))
    tip = builder.AddSystem(ConstantValueSource(AbstractValue.Make(RigidTransform())))
    builder.Connect(source.get_output_port(), block.GetInputPort("rgb_image"))
    builder.Connect(tip.get_output_port(), block.GetInputPort("tip_pose"))
    simulator = Simulator(builder.Build())

    def bar() -> np.ndarray:
        context = block.GetMyContextFromRoot(simulator.get_context())
        return block.GetOutputPort("c_image").Eval(context).copy()

    return block, simulator, bar


def test_the_block_takes_the_workers_answers_and_predicts_itself_once_it_is_closed(frames):
    block, simulator, bar = _block_on_a_still_frame(frames[1], worker=True)
    # Updates at 0, 0.1, 0.2 and 0.3: the first in process (nothing was handed over
    # yet), the others on the frames handed over 0.1 ms after the tick before.
    simulator.AdvanceTo(0.35)
    assert block.prefetched_frames == 3 and len(block.update_seconds) == 4
    block.close()
    simulator.AdvanceTo(0.65)
    assert block.prefetched_frames == 3 and len(block.update_seconds) == 7
    # The same bar as a block that never had a worker.
    alone, alone_simulator, alone_bar = _block_on_a_still_frame(frames[1], worker=False)
    alone_simulator.AdvanceTo(0.65)
    assert alone.prefetched_frames == 0 and len(alone.update_seconds) == 7
    np.testing.assert_array_equal(bar(), alone_bar())
    assert bar().max() > 0.0


def test_the_prefetch_delay_must_lie_inside_a_frame_period(worker):
    with pytest.raises(ValueError, match="prefetch_delay_s"):
        ImageCompletion(lambda frame: None, None, (640, 480), np.zeros(2), 0.008, 0.1,
                        n=320, m=32, rate_hz=10.0, prefetch=worker, prefetch_delay_s=0.1)


def test_a_trial_with_the_worker_reads_what_the_network_reads_in_process(tmp_path):
    """Stepped image-mode trials with and without the worker, up to the first cuts
    through: the same progress bar at every logged sample."""
    bars = {}
    for in_worker in (True, False):
        scenario = load_scenario(overrides=[
            "simulation.progress=false", "perception.mode=image", "simulation.max_time_s=150",
            f"perception.image_worker={str(in_worker).lower()}"])
        folder = tmp_path / str(in_worker)
        block = {}
        run_trial(scenario, out_dir=folder,
                  on_chunk=lambda trial, root, block=block: block.setdefault(
                      "image", trial.controller["image_completion"]))
        times, c_image = read_signal_log(folder / SIGNAL_LOG)["c_image"]
        bars[in_worker] = (times, c_image)
        frames = len(block["image"].update_seconds)
        # With the worker every frame's answer came from it (the first update, at t = 0,
        # has no frame yet; frame 0 is handed over just after it).
        assert frames > 1000
        assert block["image"].prefetched_frames == (frames if in_worker else 0)
    np.testing.assert_array_equal(bars[True][0], bars[False][0])
    np.testing.assert_array_equal(bars[True][1], bars[False][1])
    assert bars[True][1].max() > 0.5  # the groove was read, not only bare shell
