"""The image network in a child process, overlapped with the rest of the simulation.

The ``image_completion`` block reads, at camera tick k + 1, the frame the camera rendered
at tick k. In a simulated trial that frame exists a whole camera period before it is
needed, so the block can hand it over as soon as it is rendered and collect the network's
answer at the next tick; in between, this process goes on with the plant, the planner and
the IK while the child runs the network on the second core.

``FramePredictorProcess(weights, frame_size, threads)`` starts ``python -m
craniodrill.perception.frame_worker`` with the checkpoint. ``submit(frame)`` copies a
frame into a memory-mapped file and returns at once; ``take(frame)`` waits for the answer
and returns it as a ``Prediction``, or None when ``frame`` is not the one submitted (the
caller then predicts in process). The child runs the same ``predict`` on the same
checkpoint (``load_image_net(fuse=True)``) with the same torch threads, so its answers
equal the in-process ones bit for bit (``tests/test_frame_worker.py``).

The protocol is one line each way per frame on the child's stdin / stdout: ``frame`` in;
``{"box": [x1, y1, x2, y2] | null, "score": s}`` out, the maps in their own memory-mapped
files. The child prints ``ready`` once its model is loaded, and ends when its stdin
closes (so it never outlives this process), removing the buffers' folder. If it dies,
``take`` says so once on stderr and returns None from then on: the block predicts in
process, the trial goes on.

No Drake imports (``perception/`` holds torch code only).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
import weakref
from pathlib import Path

import numpy as np

FRAME, COMPLETION, DRILL = "frame.u8", "completion.f32", "drill.b"


def _buffer_dir() -> str:
    """A folder for the frame buffers: RAM-backed /dev/shm where there is one."""
    shm = Path("/dev/shm")
    return tempfile.mkdtemp(prefix="craniodrill-frames-",
                            dir=str(shm) if shm.is_dir() else None)


def _maps(folder: Path, width: int, height: int, mode: str) -> tuple[np.memmap, ...]:
    return (np.memmap(folder / FRAME, np.uint8, mode, shape=(height, width, 3)),
            np.memmap(folder / COMPLETION, np.float32, mode, shape=(height, width)),
            np.memmap(folder / DRILL, np.bool_, mode, shape=(height, width)))


def _stop(process: subprocess.Popen, folder: str) -> None:
    """End the child (closing its stdin ends it) and remove the buffers."""
    try:
        if process.poll() is None:
            process.stdin.close()
            process.wait(timeout=5)
    except (OSError, subprocess.TimeoutExpired):
        process.kill()
    shutil.rmtree(folder, ignore_errors=True)


class FramePredictorProcess:
    """``predict`` of one checkpoint in a child process, one frame in flight at a time."""

    def __init__(self, weights: Path, frame_size: tuple[int, int], threads: int = 1):
        width, height = frame_size
        self._folder = Path(_buffer_dir())
        self._frame, self._completion, self._drill = _maps(self._folder, width, height, "w+")
        self._process = subprocess.Popen(
            [sys.executable, "-m", "craniodrill.perception.frame_worker", str(weights),
             str(width), str(height), str(threads), str(self._folder)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE,
        )
        self._finalizer = weakref.finalize(self, _stop, self._process, str(self._folder))
        self._pending: np.ndarray | None = None  # the frame in flight
        self.failed = False

    def submit(self, frame: np.ndarray) -> None:
        """Hand ``frame`` (H×W×3 uint8) to the child; an answer not taken is dropped."""
        if self.failed:
            return
        if self._pending is not None:
            self._answer()
        self._frame[...] = frame
        if self._send("frame"):
            self._pending = frame

    def take(self, frame: np.ndarray):
        """The ``Prediction`` of ``frame`` when it is the frame submitted, else None."""
        from craniodrill.perception.image_net import Prediction

        if self._pending is None:
            return None
        submitted, self._pending = self._pending, None
        answer = self._answer()
        if answer is None or not (frame is submitted or np.array_equal(frame, submitted)):
            return None
        box = answer["box"]
        return Prediction(None if box is None else np.asarray(box, dtype=np.float64),
                          float(answer["score"]), np.array(self._completion),
                          np.array(self._drill))

    def close(self) -> None:
        self._finalizer()

    def _send(self, line: str) -> bool:
        try:
            self._process.stdin.write(line.encode() + b"\n")
            self._process.stdin.flush()
            return True
        except OSError:
            self._fail()
            return False

    def _answer(self) -> dict | None:
        while True:
            line = self._process.stdout.readline()
            if not line:
                self._fail()
                return None
            if line.strip() == b"ready":  # the child's model is loaded
                continue
            return json.loads(line)

    def _fail(self) -> None:
        if not self.failed:
            print(f"craniodrill: the image network's worker process ended (exit status "
                  f"{self._process.poll()}); predicting in this process from now on",
                  file=sys.stderr, flush=True)
        self.failed = True
        self._pending = None


def serve(weights: str, width: int, height: int, threads: int, folder: str) -> None:
    """The child: load the checkpoint, then answer one ``frame`` line at a time."""
    import cv2  # noqa: F401  (cv2 before torch, as everywhere in the project)
    import torch

    from craniodrill.perception.image_net import predict
    from craniodrill.perception.image_training import load_image_net

    if threads > 0:
        torch.set_num_threads(threads)
    model = load_image_net(Path(weights), fuse=True)
    frame, completion, drill = _maps(Path(folder), width, height, "r+")
    out = sys.stdout.buffer
    try:
        out.write(b"ready\n")
        out.flush()
        for line in sys.stdin.buffer:
            if line.strip() != b"frame":
                break
            prediction = predict(model, np.asarray(frame))
            completion[...] = prediction.completion_full
            drill[...] = prediction.drill_full
            box = None if prediction.box_px is None else [float(v) for v in prediction.box_px]
            out.write(json.dumps({"box": box, "score": prediction.score}).encode() + b"\n")
            out.flush()
    except BrokenPipeError:
        pass  # the parent is gone
    finally:
        # The buffers go with the child too, so a parent killed outright leaves none.
        shutil.rmtree(folder, ignore_errors=True)


if __name__ == "__main__":
    weights_arg, width_arg, height_arg, threads_arg, folder_arg = sys.argv[1:6]
    serve(weights_arg, int(width_arg), int(height_arg), int(threads_arg), folder_arg)
