"""Force-based completion: an LSTM-RNN from the last 16 s of force and tip motion to the
completion at the drill over the next 4 s (paper Sec. III-B; torch only, no Drake).

Signals (one row per sample at ``rate_hz`` = f = 20 Hz; the 7 inputs, then the target):

====  ==========  ===================================================================
col   name        meaning (SI units)
====  ==========  ===================================================================
0-2   force_x/y/z force sensor sample (force ON the specimen, F_R axes), N
3-4   x, y        drill-tip position relative to the circle centre (x0, y0), F_R axes, m
5     z           drill-tip height in F_R, m (the network sees it relative, see below)
6     v_z         (z_k - z_{k-1}) f, m/s (0 at the first sample of a trial)
7     completion  ground truth: c at the circle point nearest the tip (the drill), 1
====  ==========  ===================================================================

``systems.force_completion.ForceFeatureWindow`` makes rows 0-6 both in the dataset
recorder and in the loop, so training and deployment see the same features.

Positions: x, y are kept (the paper feeds them) relative to the circle centre, which is
where the drill is along the circle whatever the centre's place in F_R. The absolute
height z does not generalise across specimens (start height, curvature and tilt differ
per specimen), so the network sees z relative to the window's last sample,
``z_k - z_{L-1}`` (the descent history over the last turn, ending at 0); this is done
inside the model (``ForceLstm.forward``) so datasets keep the raw height.

Windows and horizon (``cut_windows``): rows are indexed s = 0..S-1. A window starting at
s0 holds the inputs of rows s0..s0+L-1; its last sample e = s0+L-1 is "now" (time t).
Its K targets are the completion of rows e+1..e+K, so output k (k = 0..K-1) is the
completion at the drill at t + (k+1)/f. Starts run s0 = 0, stride, ... while
s0+L+K <= S: ``(S-L-K) // stride + 1`` windows, none when S < L+K.

Accuracy (``accuracy_curve``): acc(Δt_k) is the share (%) of windows whose output k is
within ``tolerance`` (0.05) of its target, reported at Δt_k = k/f, k = 0..K-1, i.e. Δt
from 0 to (K-1)/f = 3.95 s: Δt = 0 is the first future value, as in the paper's
acc(0). Fit: least squares acc(Δt) = a Δt + b (%), over those K points.

Dataset folder (``craniodrill dataset force``; ``diagrams.force_dataset`` writes it)::

    DIR/index.json   {"kind": "egg" | "mouse", "rate_hz": 20.0,
                      "channels": [the 8 names above, in order],
                      "trials": [{"file": "trials/t0000.npy", "trial": 0, "seed": 2000,
                                  "split": "train" | "val" | "test", "rows": S}, ...],
                      "counts": {...}, "recorded_with": {...}, "note": "..."}
    DIR/trials/tNNNN.npy   one trial: an S x 8 float64 array, rows as above

The split is 80/10/10 by trial (``diagrams.dataset.split_of_trials``): windows of one
trial overlap, so they never straddle splits. Training and evaluation take one folder or
several (recordings with different settings), whose splits are pooled by name.

Network (structure after He et al. 2019, whose RNN runs LSTM layers over a short
history of sensor samples and maps the last hidden state through fully connected layers
to the predicted future): input normalisation (per-channel mean/std of the training
windows, stored as buffers in the state dict) -> LSTM (``layers`` x ``hidden``) over the
L samples -> last hidden state -> Linear(hidden, head_hidden) + ReLU -> Linear(head_hidden,
K) -> sigmoid: K values in [0, 1]. Sizes are chosen for the 2 ms budget on 2 CPU cores
(``measure_lstm_ms``): one layer of 64 units took 1.2 ms a window with one torch thread
on this project's 2-core machine under a load of ~5 (2 layers x 32: 1.3 ms; 1 x 32:
0.75 ms); two threads are slower (``make_predictor``). The paper's own sizes are in its
supplementary material, not available here.

Turn-aligned head (``turn_aligned``, on in the shipped weights): the window is exactly
one turn (L = 320 samples at 20 Hz = the 16 s period) and the drill moves one circle
point per sample, so the point output k is about (the drill's point one turn later,
k + 1 samples ahead) is the point the drill was at at window sample k. A plain LSTM
must carry what it felt there through up to 320 steps into its last state; this head
instead gives output k the last hidden state (what is happening now), the hidden state
after sample k and sample k's normalised inputs, through one small MLP shared by the K
outputs. Same LSTM, same cost per window (the head is K small matrix products).

Checkpoints: ``torch.save({"state_dict", "metadata"})``; ``metadata["format"]`` is
``CHECKPOINT_FORMAT``; ``write_accuracy_fit`` adds ``metadata["acc_fit"] = {"a", "b"}``,
which fusion reads (never the paper's constants).
"""

import hashlib
import json
import math
import platform
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812  (the usual torch idiom)
from torch import nn

from craniodrill.perception.torch_threads import torch_threads

CHECKPOINT_FORMAT = "craniodrill.force_lstm/1"
INDEX = "index.json"
CHANNELS = ("force_x", "force_y", "force_z", "x", "y", "z", "v_z", "completion")
N_INPUTS = 7
Z_COLUMN = 5
V_Z_COLUMN = 6
COMPLETION_COLUMN = 7


@dataclass
class ForceLstmConfig:
    window: int = 320  # L: input samples (l = 16 s at f), 1
    horizon: int = 80  # K: future completion values (k = 4 s at f), 1
    rate_hz: float = 20.0  # f: sample rate of inputs and targets, Hz
    hidden: int = 64  # LSTM hidden units, 1
    layers: int = 1  # stacked LSTM layers, 1
    head_hidden: int = 64  # units of the fully connected layer before the output, 1
    z_relative_to_last: bool = True  # feed z - z[last] (module docstring), -
    tolerance: float = 0.05  # accuracy tolerance on completion, 1
    # Output k also reads the hidden state and inputs at window sample k: where the drill
    # passed that point one turn ago (module docstring, "turn-aligned head"), -
    turn_aligned: bool = True
    # Input channels (names of CHANNELS[:7]) the network does not see: zero after
    # normalisation. In the closed loop the height and descent speed also carry the
    # planner's own answer to earlier estimates (a point estimated cut is no longer
    # lowered and stands above its neighbours, and the drill rides over it), so a network
    # that reads them can confirm itself (README, *Force-based completion*), -
    ignored_inputs: tuple[str, ...] = ()


@dataclass
class ForceTrainingConfig:
    learning_rate: float = 2e-3  # AdamW peak learning rate, 1
    weight_decay: float = 1e-4  # AdamW weight decay, 1
    warmup_fraction: float = 0.03  # linear warm-up share of the steps, 1
    huber_beta: float = 0.05  # smooth-L1 transition (= the accuracy tolerance), 1
    # Loss weight 1 + top_weight * target: more weight where the target completion is
    # high (the few windows near cut-through, which fusion needs most). 0: plain, 1
    top_weight: float = 0.0
    stride_val: int = 4  # window stride on the val split, samples
    val_windows: int = 2048  # most val windows used for model selection, 1
    eval_every: int = 200  # steps between val evaluations (best kept), steps
    norm_windows: int = 4096  # most training windows the normalisation is taken from, 1
    threads: int = 1  # torch threads while training (2 measured slower here), 1
    grad_clip: float = 1.0  # gradient norm clip, 1
    # Training windows get white noise on the tip height, of a standard deviation drawn
    # per window from U(0, height_jitter_m), and v_z the noise's difference (``jitter_height``):
    # a real-time arm's measured height wiggles by a few um (the LCM emulator's did by
    # 1-4 um, which a network trained on a stepped simulation read as drilling), m
    height_jitter_m: float = 5e-6
    # Per-step decay of an exponential moving average of the weights
    # (torch.optim.swa_utils, as ``image_training``): model selection and the checkpoint
    # then use the average. 0: off (the shipped weights before 2026-12-25), 1
    ema_decay: float = 0.0
    # Forward pass under torch.autocast("cpu", bfloat16) (oneDNN's bf16 LSTM and linear
    # layers where the CPU has them); weights, optimiser and loss in float32, and the
    # deployed network runs in float32, -
    autocast_bf16: bool = False

    def __post_init__(self):
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"train force --ema-decay: must be in [0, 1), got {self.ema_decay}")


# -- windows -------------------------------------------------------------------------------


def window_starts(rows: int, window: int, horizon: int, stride: int = 1) -> np.ndarray:
    """First rows s0 of the windows of a sequence of ``rows`` samples (module docstring)."""
    if stride < 1:
        raise ValueError(f"stride must be at least 1, got {stride}")
    last = rows - window - horizon
    if last < 0:
        return np.zeros(0, dtype=int)
    return np.arange(0, last + 1, stride)


def gather_windows(
    sequence: np.ndarray, starts: np.ndarray, window: int, horizon: int
) -> tuple[np.ndarray, np.ndarray]:
    """Inputs (N, L, 7) = rows s0..s0+L-1, columns 0-6; targets (N, K) = completion of
    rows s0+L..s0+L+K-1, for each start s0."""
    starts = np.asarray(starts, dtype=int)
    rows = starts[:, None] + np.arange(window)[None, :]
    future = starts[:, None] + window + np.arange(horizon)[None, :]
    inputs = sequence[rows][..., :N_INPUTS]
    targets = sequence[future, COMPLETION_COLUMN]
    return inputs, targets


def cut_windows(
    sequence: np.ndarray, window: int = 320, horizon: int = 80, stride: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """Cuts an S x 8 trial into inputs (N, L, 7) and targets (N, K): window i starts at
    row s0 = i*stride; targets are the completion of the K rows after its last row
    (e = s0+L-1): rows e+1..e+K. S < L+K gives N = 0."""
    sequence = np.asarray(sequence, dtype=float)
    if sequence.ndim != 2 or sequence.shape[1] != len(CHANNELS):
        raise ValueError(f"a trial must be S x {len(CHANNELS)}, got {sequence.shape}")
    starts = window_starts(len(sequence), window, horizon, stride)
    if len(starts) == 0:
        return np.zeros((0, window, N_INPUTS)), np.zeros((0, horizon))
    return gather_windows(sequence, starts, window, horizon)


def relative_inputs(windows: np.ndarray, z_relative_to_last: bool = True) -> np.ndarray:
    """The inputs the network normalises: z replaced by z - z[last] when asked."""
    windows = np.array(windows, dtype=float)
    if z_relative_to_last:
        windows[..., Z_COLUMN] -= windows[..., -1:, Z_COLUMN]
    return windows


def normalisation_of(
    windows: np.ndarray, z_relative_to_last: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Per-input-channel mean and std (7,) over all rows of ``windows`` (N, L, 7), after
    ``relative_inputs``. A constant channel gets std 1 (it is then only centred)."""
    rows = relative_inputs(windows, z_relative_to_last).reshape(-1, N_INPUTS)
    mean = rows.mean(axis=0)
    std = rows.std(axis=0)
    std = np.where(std > 1e-12, std, 1.0)
    return mean, std


# -- the network ---------------------------------------------------------------------------


class ForceLstm(nn.Module):
    """Raw windows (B, L, 7) in SI units -> completion (B, K) in [0, 1]."""

    def __init__(self, config: ForceLstmConfig | None = None):
        super().__init__()
        self.config = config or ForceLstmConfig()
        c = self.config
        self.lstm = nn.LSTM(N_INPUTS, c.hidden, c.layers, batch_first=True)
        if c.turn_aligned:
            if c.horizon > c.window:
                raise ValueError(f"turn_aligned needs horizon <= window, got {c.horizon} > "
                                 f"{c.window}")
            # One small head shared by the K outputs: [h_last, h_k, x_k] -> logit k.
            width = 2 * c.hidden + N_INPUTS
            self.head = nn.Sequential(
                nn.Linear(width, c.head_hidden), nn.ReLU(), nn.Linear(c.head_hidden, 1)
            )
        elif c.head_hidden > 0:
            self.head = nn.Sequential(
                nn.Linear(c.hidden, c.head_hidden), nn.ReLU(), nn.Linear(c.head_hidden, c.horizon)
            )
        else:
            self.head = nn.Sequential(nn.Linear(c.hidden, c.horizon))
        # float64: positions in m and their differences need more than float32's digits.
        self.register_buffer("input_mean", torch.zeros(N_INPUTS, dtype=torch.float64))
        self.register_buffer("input_std", torch.ones(N_INPUTS, dtype=torch.float64))
        unknown = set(c.ignored_inputs) - set(CHANNELS[:N_INPUTS])
        if unknown:
            raise ValueError(f"ignored_inputs: unknown channel(s) {sorted(unknown)}; the inputs "
                             f"are {list(CHANNELS[:N_INPUTS])}")
        self._seen = torch.tensor([name not in c.ignored_inputs for name in CHANNELS[:N_INPUTS]],
                                  dtype=torch.float32)
        self.metadata: dict = {}

    def set_normalisation(self, mean: np.ndarray, std: np.ndarray) -> None:
        self.input_mean.copy_(torch.as_tensor(np.asarray(mean), dtype=torch.float64))
        self.input_std.copy_(torch.as_tensor(np.asarray(std), dtype=torch.float64))

    def normalise(self, windows: torch.Tensor) -> torch.Tensor:
        """(B, L, 7) raw -> relative and normalised, float32."""
        x = windows.to(torch.float64)
        if self.config.z_relative_to_last:
            z = x[..., Z_COLUMN] - x[..., -1:, Z_COLUMN]
            x = torch.cat([x[..., :Z_COLUMN], z[..., None], x[..., Z_COLUMN + 1 :]], dim=-1)
        normalised = ((x - self.input_mean) / self.input_std).to(torch.float32)
        return normalised * self._seen if self.config.ignored_inputs else normalised

    def logits(self, windows: torch.Tensor) -> torch.Tensor:
        inputs = self.normalise(windows)
        hidden, _ = self.lstm(inputs)
        if not self.config.turn_aligned:
            return self.head(hidden[:, -1])
        horizon = self.config.horizon
        last = hidden[:, -1:].expand(-1, horizon, -1)
        aligned = torch.cat([last, hidden[:, :horizon], inputs[:, :horizon]], dim=-1)
        return self.head(aligned)[..., 0]

    def forward(self, windows: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.logits(windows))


def predict_batch(model: ForceLstm, windows: np.ndarray, batch: int = 512) -> np.ndarray:
    """(N, L, 7) raw windows -> (N, K) predictions, in batches, no gradients."""
    outputs = []
    with torch.inference_mode():
        for first in range(0, len(windows), batch):
            chunk = torch.as_tensor(np.asarray(windows[first : first + batch]))
            outputs.append(model(chunk).numpy().astype(float))
    if not outputs:
        return np.zeros((0, model.config.horizon))
    return np.concatenate(outputs)


def predict(model: ForceLstm, window: np.ndarray) -> np.ndarray:
    """One raw window (L, 7), SI units -> c_force (K,) in [0, 1]."""
    window = np.asarray(window, dtype=float)
    expected = (model.config.window, N_INPUTS)
    if window.shape != expected:
        raise ValueError(f"force window must be {expected}, got {window.shape}")
    with torch.inference_mode():
        return model(torch.as_tensor(window[None])).numpy()[0].astype(float)


def make_predictor(model: ForceLstm, threads: int = 1):
    """``predict`` bound to ``model`` for ``systems.force_completion.ForceCompletion``,
    run with ``threads`` torch threads (restored after each call; switching costs
    nothing measurable). One thread is the fastest for this network: its per-step
    matrices are too small to share, and with two threads each of the L sequential
    steps waits on the other thread (5-10x slower, far worse on a loaded machine)."""

    def predict_window(window: np.ndarray) -> np.ndarray:
        with torch_threads(threads):
            return predict(model, window)

    return predict_window


def measure_lstm_ms(model: ForceLstm, threads: int = 1, repeats: int = 100) -> float:
    """Median wall time (ms) of one ``predict`` with ``threads`` torch threads (1 is the
    deployed setting: ``make_predictor``)."""
    with torch_threads(threads):
        rng = np.random.default_rng(0)
        window = rng.normal(size=(model.config.window, N_INPUTS)) * model.input_std.numpy()
        window += model.input_mean.numpy()
        for _ in range(10):
            predict(model, window)
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            predict(model, window)
            times.append(time.perf_counter() - start)
        return float(np.median(times) * 1e3)


# -- datasets ------------------------------------------------------------------------------


DatasetDirs = str | Path | Sequence[str | Path]


def dataset_dirs(dataset_dir: DatasetDirs) -> list[Path]:
    """One dataset folder or several (their splits are pooled: train with train, val with
    val, test with test), as a list of paths."""
    if isinstance(dataset_dir, (str, Path)):
        return [Path(dataset_dir)]
    folders = [Path(folder) for folder in dataset_dir]
    if not folders:
        raise ValueError("force dataset: no dataset folder given")
    return folders


def read_index(dataset_dir: str | Path) -> dict:
    path = Path(dataset_dir) / INDEX
    try:
        index = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise ValueError(f"{path}: cannot read a force dataset index ({error})") from None
    if list(index.get("channels", [])) != list(CHANNELS) or "trials" not in index:
        raise ValueError(f"{path}: not a force dataset (channels must be {list(CHANNELS)})")
    return index


def dataset_kind(dataset_dir: DatasetDirs) -> str | None:
    """The specimen kind of one or several dataset folders (all must agree)."""
    folders = dataset_dirs(dataset_dir)
    kinds = [read_index(folder).get("kind") for folder in folders]
    for folder, kind in zip(folders, kinds, strict=True):
        if kind != kinds[0]:
            raise ValueError(f"{folder / INDEX}: kind {kind!r} differs from "
                             f"{folders[0] / INDEX}'s {kinds[0]!r}")
    return kinds[0]


def load_trials(dataset_dir: DatasetDirs, split: str) -> list[np.ndarray]:
    """The S x 8 arrays of one split's trials, in index order (folder by folder)."""
    trials = []
    for folder in dataset_dirs(dataset_dir):
        for entry in read_index(folder)["trials"]:
            if entry["split"] != split:
                continue
            path = folder / entry["file"]
            try:
                sequence = np.load(path)
            except (OSError, ValueError) as error:
                raise ValueError(f"{path}: cannot read a force trial ({error})") from None
            if sequence.ndim != 2 or sequence.shape[1] != len(CHANNELS):
                raise ValueError(
                    f"{path}: a trial must be S x {len(CHANNELS)}, got {sequence.shape}"
                )
            trials.append(np.asarray(sequence, dtype=float))
    return trials


def split_windows(
    dataset_dir: DatasetDirs, split: str, config: ForceLstmConfig, stride: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """All windows of a split: inputs (N, L, 7), targets (N, K)."""
    inputs, targets = [], []
    for sequence in load_trials(dataset_dir, split):
        x, y = cut_windows(sequence, config.window, config.horizon, stride)
        inputs.append(x)
        targets.append(y)
    if not inputs:
        return np.zeros((0, config.window, N_INPUTS)), np.zeros((0, config.horizon))
    return np.concatenate(inputs), np.concatenate(targets)


def _folder_hash(folder: Path) -> str:
    digest = hashlib.sha256((folder / INDEX).read_bytes())
    for entry in read_index(folder)["trials"]:
        path = folder / entry["file"]
        digest.update(entry["file"].encode())
        digest.update(path.read_bytes() if path.exists() else b"missing")
    return digest.hexdigest()


def dataset_hash(dataset_dir: DatasetDirs) -> str:
    """sha256 of index.json and of every trial file's bytes (several folders: of their
    hashes, in order)."""
    hashes = [_folder_hash(folder) for folder in dataset_dirs(dataset_dir)]
    if len(hashes) == 1:
        return hashes[0]
    return hashlib.sha256("".join(hashes).encode()).hexdigest()


def dataset_label(dataset_dir: DatasetDirs) -> str | list[str]:
    """The folder (or folders) as recorded in a checkpoint's metadata."""
    folders = [str(folder) for folder in dataset_dirs(dataset_dir)]
    return folders[0] if len(folders) == 1 else folders


def _split_error_path(dataset_dir: DatasetDirs) -> str:
    return ", ".join(str(folder / INDEX) for folder in dataset_dirs(dataset_dir))


def jitter_height(window: np.ndarray, sigma_m: float, rate_hz: float,
                  rng: np.random.Generator) -> np.ndarray:
    """A copy of one window (L, 7) whose tip height carries white noise of std
    ``sigma_m`` (m) and whose v_z is the noisy height's backward difference: the noise
    e_0..e_L on L + 1 samples, z_k += e_{k+1}, v_z_k += (e_{k+1} - e_k) * rate_hz."""
    noise = rng.normal(0.0, sigma_m, size=len(window) + 1)
    jittered = np.array(window, dtype=float)
    jittered[:, Z_COLUMN] += noise[1:]
    jittered[:, V_Z_COLUMN] += np.diff(noise) * rate_hz
    return jittered


class WindowSampler:
    """Random training windows drawn from a split's trials without materialising them
    all (a 5000-row trial has ~4600 overlapping windows); ``height_jitter_m`` > 0 adds
    ``jitter_height`` noise of a per-window std from U(0, height_jitter_m)."""

    def __init__(self, trials: list[np.ndarray], config: ForceLstmConfig, seed: int,
                 height_jitter_m: float = 0.0):
        self._trials = trials
        self._config = config
        self._height_jitter_m = float(height_jitter_m)
        self._index = [
            (t, s)
            for t, sequence in enumerate(trials)
            for s in window_starts(len(sequence), config.window, config.horizon)
        ]
        self._rng = np.random.default_rng(seed)

    def __len__(self) -> int:
        return len(self._index)

    def sample(self, count: int) -> tuple[np.ndarray, np.ndarray]:
        picks = self._rng.integers(0, len(self._index), size=count)
        inputs, targets = [], []
        for pick in picks:
            trial, start = self._index[pick]
            x, y = gather_windows(
                self._trials[trial], np.array([start]), self._config.window,
                self._config.horizon,
            )
            window = x[0]
            if self._height_jitter_m > 0:
                window = jitter_height(window, self._rng.uniform(0.0, self._height_jitter_m),
                                       self._config.rate_hz, self._rng)
            inputs.append(window)
            targets.append(y[0])
        return np.stack(inputs), np.stack(targets)


# -- training ------------------------------------------------------------------------------


def learning_rate_factor(progress: float, warmup_fraction: float) -> float:
    """Linear warm-up, then cosine decay to 0 over the run (progress in [0, 1])."""
    if progress < warmup_fraction:
        return (progress + 1e-3) / warmup_fraction
    span = max(1.0 - warmup_fraction, 1e-9)
    return 0.5 * (1.0 + math.cos(math.pi * min((progress - warmup_fraction) / span, 1.0)))


def force_loss(
    model: ForceLstm, inputs: torch.Tensor, targets: torch.Tensor, beta: float,
    top_weight: float = 0.0, autocast_bf16: bool = False,
):
    """Smooth L1 between prediction and target: L1-like beyond the accuracy tolerance,
    which is what acc(Δt) counts; weighted by 1 + top_weight * target. With
    ``autocast_bf16`` the forward pass runs under bf16 autocast, the loss in float32."""
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast_bf16):
        predicted = model(inputs)
    predicted = predicted.float()
    if not top_weight:
        return F.smooth_l1_loss(predicted, targets, beta=beta)
    loss = F.smooth_l1_loss(predicted, targets, beta=beta, reduction="none")
    return ((1.0 + top_weight * targets) * loss).mean()


def val_metrics(
    model: ForceLstm, inputs: np.ndarray, targets: np.ndarray, beta: float,
    top_weight: float = 0.0,
) -> dict:
    predicted = predict_batch(model, inputs)
    error = np.abs(predicted - targets)
    loss = (np.where(error < beta, 0.5 * error**2 / beta, error - 0.5 * beta)
            * (1.0 + top_weight * targets)).mean()
    acc = accuracy_of_predictions(predicted, targets, model.config.tolerance)
    return {"loss": float(loss), "mae": float(error.mean()), "acc_at_0": float(acc[0]),
            "acc_mean": float(acc.mean()), "n_windows": int(len(inputs))}


def train_force_lstm(
    dataset_dir: DatasetDirs,
    out_path: str | Path,
    steps: int = 4000,
    seed: int = 0,
    batch_size: int = 64,
    time_limit_s: float | None = 1500.0,
    config: ForceLstmConfig | None = None,
    train_config: ForceTrainingConfig | None = None,
    progress: bool = True,
) -> dict:
    """Trains on the ``train`` split (CPU, seeded), keeps the state with the best val loss
    (when there is a val split), writes the checkpoint; returns its metadata.

    A time limit ends the run early (the cosine schedule is re-planned from the measured
    step time so that it ends with the time); otherwise the run is reproducible."""
    from tqdm import tqdm

    config = config or ForceLstmConfig()
    train_config = train_config or ForceTrainingConfig()
    arguments = {"dataset_dir": dataset_label(dataset_dir), "out_path": str(out_path),
                 "steps": steps, "seed": seed, "batch_size": batch_size,
                 "time_limit_s": time_limit_s}
    start = time.perf_counter()
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(train_config.threads)
    # Gradients that travel back through hundreds of LSTM steps from a fresh network
    # decay into denormal floats, which x86 computes ~5x slower: flush them to zero.
    torch.set_flush_denormal(True)
    try:
        torch.manual_seed(seed)
        kind = dataset_kind(dataset_dir)
        sampler = WindowSampler(load_trials(dataset_dir, "train"), config, seed,
                                train_config.height_jitter_m)
        if len(sampler) == 0:
            raise ValueError(
                f"{_split_error_path(dataset_dir)}: no training window (trials shorter than "
                f"L + K = {config.window + config.horizon} rows?)"
            )
        model = ForceLstm(config)
        norm_inputs, _ = sampler.sample(min(train_config.norm_windows, len(sampler)))
        mean, std = normalisation_of(norm_inputs, config.z_relative_to_last)
        model.set_normalisation(mean, std)
        val_inputs, val_targets = split_windows(dataset_dir, "val", config,
                                                train_config.stride_val)
        if len(val_inputs) > train_config.val_windows:
            keep = np.random.default_rng(seed).choice(
                len(val_inputs), train_config.val_windows, replace=False
            )
            val_inputs, val_targets = val_inputs[np.sort(keep)], val_targets[np.sort(keep)]
        optimiser = torch.optim.AdamW(model.parameters(), lr=train_config.learning_rate,
                                      weight_decay=train_config.weight_decay)
        best = {"loss": math.inf, "state": None, "step": 0, "metrics": None}
        average = (torch.optim.swa_utils.AveragedModel(
            model, multi_avg_fn=torch.optim.swa_utils.get_ema_multi_avg_fn(
                train_config.ema_decay), use_buffers=True)
            if train_config.ema_decay > 0 else None)

        def selected() -> ForceLstm:
            """What is validated and kept: the weight average when there is one."""
            return average.module if average is not None else model

        def check_val(step: int) -> None:
            if not len(val_inputs):
                return
            candidate = selected()
            candidate.eval()
            metrics = val_metrics(candidate, val_inputs, val_targets, train_config.huber_beta,
                                  train_config.top_weight)
            model.train()
            if metrics["loss"] < best["loss"]:
                best.update(loss=metrics["loss"], step=step, metrics=metrics,
                            state={k: v.clone() for k, v in candidate.state_dict().items()})

        history: list[dict] = []
        planned, step, loop_start = steps, 0, time.perf_counter()
        chunk = max(steps // 50, 1)
        running, count = 0.0, 0
        bar = tqdm(total=steps, desc="train force lstm", unit="step", disable=not progress,
                   file=sys.stderr)
        model.train()
        while step < planned:
            if time_limit_s and time.perf_counter() - start >= time_limit_s:
                break
            for group in optimiser.param_groups:
                group["lr"] = train_config.learning_rate * learning_rate_factor(
                    step / planned, train_config.warmup_fraction
                )
            inputs, targets = sampler.sample(batch_size)
            loss = force_loss(model, torch.as_tensor(inputs),
                              torch.as_tensor(targets, dtype=torch.float32),
                              train_config.huber_beta, train_config.top_weight,
                              train_config.autocast_bf16)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(model.parameters(), train_config.grad_clip)
            optimiser.step()
            if average is not None:
                average.update_parameters(model)
            step += 1
            running += float(loss.detach())
            count += 1
            bar.update(1)
            if count == chunk:
                history.append({"step": step, "loss": running / count})
                bar.set_postfix(loss=f"{running / count:.4f}")
                running, count = 0.0, 0
                if time_limit_s:
                    per_step = (time.perf_counter() - loop_start) / step
                    left = time_limit_s - (time.perf_counter() - start)
                    planned = min(steps, max(step + int(left / per_step), step + 1))
                    bar.total = planned
            if step % train_config.eval_every == 0:
                check_val(step)
        if count:
            history.append({"step": step, "loss": running / count})
        bar.close()
        check_val(step)
        if best["state"] is not None:
            model.load_state_dict(best["state"])
        elif average is not None:
            model.load_state_dict(average.module.state_dict())
        model.eval()
        metadata = {
            "format": CHECKPOINT_FORMAT,
            "kind": kind,
            "config": asdict(config),
            "train_config": asdict(train_config),
            "channels": list(CHANNELS),
            "normalisation": {"mean": [float(v) for v in mean], "std": [float(v) for v in std],
                              "channels": list(CHANNELS[:N_INPUTS]),
                              "z_relative_to_last": config.z_relative_to_last},
            "dataset_dir": dataset_label(dataset_dir),
            "dataset_hash": dataset_hash(dataset_dir),
            "n_train_windows": len(sampler),
            "arguments": arguments,
            "command_line": list(sys.argv),
            "torch_version": str(torch.__version__),
            "python": platform.python_version(),
            "seed": seed,
            "steps_done": step,
            "best_step": best["step"] if best["state"] is not None else step,
            "history": history,
            "val_metrics": best["metrics"],
            "lstm_ms_median": measure_lstm_ms(model, threads=1, repeats=30),
            "lstm_threads": 1,
            "wall_time_s": time.perf_counter() - start,
        }
        model.metadata = metadata
        save_checkpoint(model, out_path, metadata)
        return metadata
    finally:
        torch.set_num_threads(previous_threads)
        torch.set_flush_denormal(False)


def save_checkpoint(model: ForceLstm, path: str | Path, metadata: dict) -> None:
    """state dict + metadata (plain Python values) in one ``torch.save`` file, written
    to a temporary name and moved in place (a crash never leaves half a file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(path.name + ".tmp")
    torch.save({"state_dict": model.state_dict(), "metadata": metadata}, str(temporary))
    temporary.replace(path)


def _read_checkpoint(path: str | Path) -> dict:
    try:
        checkpoint = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as error:  # noqa: BLE001  (torch raises many kinds for a bad file)
        raise ValueError(f"{path}: cannot read a force-LSTM checkpoint ({error})") from None
    if not isinstance(checkpoint, dict) or not isinstance(checkpoint.get("metadata"), dict):
        raise ValueError(f"{path}: not a force-LSTM checkpoint ({CHECKPOINT_FORMAT})")
    if checkpoint["metadata"].get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a force-LSTM checkpoint ({CHECKPOINT_FORMAT})")
    return checkpoint


def load_force_lstm(path: str | Path) -> ForceLstm:
    """The model of a checkpoint, in eval mode, with ``.metadata``; a missing, bad or
    foreign file raises ValueError naming it."""
    checkpoint = _read_checkpoint(path)
    metadata = checkpoint["metadata"]
    try:
        # Checkpoints from before the turn-aligned head have no such key: plain head.
        model = ForceLstm(ForceLstmConfig(**{"turn_aligned": False, **metadata["config"]}))
        model.load_state_dict(checkpoint["state_dict"])
    except (KeyError, TypeError, RuntimeError) as error:
        raise ValueError(f"{path}: force-LSTM checkpoint does not match ({error})") from None
    model.eval()
    model.metadata = metadata
    return model


def write_accuracy_fit(
    checkpoint_path: str | Path, a: float, b: float, split: str | None = None,
    blind_level: float | None = None,
) -> None:
    """Stores ``metadata["acc_fit"] = {"a": a, "b": b, "split": split}`` (acc(Δt) = a Δt +
    b, %, Δt in s; ``split``: the dataset split it was measured on) in the checkpoint,
    for fusion's weights w2; with ``blind_level`` (``force_blind_level``) also
    ``metadata["force_blind_level"]``."""
    checkpoint = _read_checkpoint(checkpoint_path)
    checkpoint["metadata"]["acc_fit"] = {"a": float(a), "b": float(b), "split": split}
    if blind_level is not None:
        checkpoint["metadata"]["force_blind_level"] = float(blind_level)
    path = Path(checkpoint_path)
    temporary = path.with_name(path.name + ".tmp")
    torch.save(checkpoint, str(temporary))
    temporary.replace(path)


# -- evaluation ----------------------------------------------------------------------------


def horizon_times(horizon: int, rate_hz: float) -> np.ndarray:
    """Δt_k = k / f for outputs k = 0..K-1 (s; output k is the value at t + (k+1)/f)."""
    return np.arange(horizon) / rate_hz


def accuracy_of_predictions(
    predicted: np.ndarray, truth: np.ndarray, tolerance: float = 0.05
) -> np.ndarray:
    """acc (K,) in %: per horizon k, the share of windows with |predicted - truth| <=
    tolerance (a small slack absorbs float rounding at the boundary)."""
    predicted, truth = np.asarray(predicted, float), np.asarray(truth, float)
    if len(predicted) == 0:
        return np.full(predicted.shape[1] if predicted.ndim == 2 else 0, np.nan)
    within = np.abs(predicted - truth) <= tolerance + 1e-9
    return 100.0 * within.mean(axis=0)


def fit_accuracy_line(dt_s: np.ndarray, acc: np.ndarray) -> tuple[float, float]:
    """Least-squares a, b of acc(Δt) = a Δt + b (numpy polyfit, degree 1)."""
    a, b = np.polyfit(np.asarray(dt_s, float), np.asarray(acc, float), 1)
    return float(a), float(b)


def accuracy_curve(
    model: ForceLstm, dataset_dir: DatasetDirs, split: str = "test",
    tolerance: float = 0.05, stride: int = 1,
) -> dict:
    """acc(Δt) over one split's windows (module docstring) and its line fit:
    {"acc_curve" (K, %), "dt_s" (K, s), "acc_at_0", "a", "b", "n_windows", "tolerance"},
    with ``errors_by_completion`` and ``over_read_percent`` of all outputs."""
    inputs, targets = split_windows(dataset_dir, split, model.config, stride)
    if len(inputs) == 0:
        raise ValueError(f"{_split_error_path(dataset_dir)}: no window in split {split!r}")
    predicted = predict_batch(model, inputs)
    acc = accuracy_of_predictions(predicted, targets, tolerance)
    dt = horizon_times(model.config.horizon, model.config.rate_hz)
    a, b = fit_accuracy_line(dt, acc)
    return {"acc_curve": [float(v) for v in acc], "dt_s": [float(v) for v in dt],
            "acc_at_0": float(acc[0]), "a": a, "b": b, "n_windows": int(len(inputs)),
            "tolerance": float(tolerance), "split": split,
            "by_completion": errors_by_completion(predicted, targets, tolerance),
            "over_read_percent": over_read_percent(predicted, targets),
            "over_read_rule": f"outputs above truth + {OVER_READ_MARGIN} where truth < "
                              f"{OVER_READ_BELOW}, % of those"}


COMPLETION_BINS = (0.0, 0.3, 0.6, 0.9, 1.0)

# Over-reads on points barely cut: fusion keeps the running maximum of the image and the
# force, so one prediction well above the truth there is locked in for good (the point
# counts as more cut than it is: an early stop, or plane fitting misled). An egg network
# trained on image-mode and oracle-mode recordings pooled read 67.5 % acc(0) on its test
# split against the shipped one's 60.8 % on the same rows, yet over-read 10 % of the
# outputs there against 0.6 %, and the full loop went 0/13 (README, Force-based completion).
OVER_READ_BELOW = 0.3  # truth under which an output is checked, 1
OVER_READ_MARGIN = 0.2  # an output above truth + this is an over-read, 1


def over_read_percent(
    predicted: np.ndarray, targets: np.ndarray, below: float = OVER_READ_BELOW,
    margin: float = OVER_READ_MARGIN,
) -> float:
    """The share (%) of outputs whose truth is under ``below`` that read more than
    ``margin`` above it (nan when there is none)."""
    predicted, targets = np.asarray(predicted, float).ravel(), np.asarray(targets, float).ravel()
    low = targets < below
    if not low.any():
        return float("nan")
    return float(100.0 * np.mean(predicted[low] > targets[low] + margin))


def _in_bins(values: np.ndarray, edges: tuple[float, ...]):
    """(lo, hi, mask of ``values`` in [lo, hi)) for each bin, the last one closed."""
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        yield lo, hi, (values >= lo) & ((values < hi) | (hi == edges[-1]) & (values <= hi))


def errors_by_completion(
    predicted: np.ndarray, targets: np.ndarray, tolerance: float,
    edges: tuple[float, ...] = COMPLETION_BINS,
) -> list[dict]:
    """Error of all outputs by true completion bin [lo, hi) (the last bin closed): the
    share of targets there, MAE, mean signed error (bias) and accuracy within
    ``tolerance`` (%). Fusion cares most about the top bin: points that are through."""
    predicted, targets = np.asarray(predicted).ravel(), np.asarray(targets).ravel()
    rows = []
    for lo, hi, inside in _in_bins(targets, edges):
        error = predicted[inside] - targets[inside]
        rows.append({
            "lo": lo, "hi": hi, "share": float(inside.mean()) if targets.size else 0.0,
            "mae": float(np.abs(error).mean()) if error.size else None,
            "bias": float(error.mean()) if error.size else None,
            "acc": float(100.0 * np.mean(np.abs(error) <= tolerance)) if error.size else None,
        })
    return rows


SIGNAL_BINS = (0.0, 0.1, 0.3, 0.5, 0.7, 0.8, 0.9, 1.0)


def signals_by_completion(
    trials: list[np.ndarray], edges: tuple[float, ...] = SIGNAL_BINS,
) -> list[dict]:
    """What the sensor shows at each true completion bin [lo, hi) (the last closed), over
    the rows of ``trials`` (S x 8): the share of rows, mean and standard deviation of
    force_z (N), mean in-plane force magnitude (N) and mean v_z (m/s). Where the force
    of two bins is the same within its spread, no network can tell them apart from it."""
    rows = np.concatenate(trials) if trials else np.zeros((0, len(CHANNELS)))
    completion, force_z = rows[:, 7], rows[:, 2]
    in_plane, v_z = np.hypot(rows[:, 0], rows[:, 1]), rows[:, 6]
    table = []
    for lo, hi, inside in _in_bins(completion, edges):
        some = bool(inside.any())
        table.append({
            "lo": lo, "hi": hi, "share": float(inside.mean()) if len(rows) else 0.0,
            "force_z_mean": float(force_z[inside].mean()) if some else None,
            "force_z_std": float(force_z[inside].std()) if some else None,
            "force_xy_mean": float(in_plane[inside].mean()) if some else None,
            "v_z_mean": float(v_z[inside].mean()) if some else None,
        })
    return table


def force_blind_level(signals: list[dict]) -> float:
    """The completion from which on the force no longer tells the bins apart: the lower
    edge of the run of ``signals_by_completion`` bins, ending at the top bin, whose mean
    force_z is within one standard deviation (the larger of the two bins') of the top
    bin's. 1.0 when the bin below the top already differs (no blind range).

    Above it the LSTM can only guess from the past (it regresses to the mean there), so
    fusion does not let it lower the image (``systems.fusion.fuse_with_memory``)."""
    measured = [row for row in signals if row.get("force_z_mean") is not None]
    if len(measured) < 2:
        return 1.0
    top = measured[-1]
    level = 1.0
    for row in reversed(measured[:-1]):
        spread = max(row["force_z_std"], top["force_z_std"])
        if abs(row["force_z_mean"] - top["force_z_mean"]) > spread:
            break
        level = row["lo"]
    return float(level)


def evaluate_force(
    model: ForceLstm, dataset_dir: DatasetDirs, split: str = "test",
    tolerance: float = 0.05, stride: int = 1, threads: int = 1,
) -> dict:
    """``accuracy_curve``, the split's ``signals_by_completion`` and the median inference
    time (ms, ``threads`` torch threads)."""
    result = accuracy_curve(model, dataset_dir, split, tolerance, stride)
    result["signals_by_completion"] = signals_by_completion(load_trials(dataset_dir, split))
    result["force_blind_level"] = force_blind_level(result["signals_by_completion"])
    result["lstm_ms_median"] = measure_lstm_ms(model, threads=threads)
    result["lstm_threads"] = threads
    return result


def plot_accuracy_curve(result: dict, png_path: str | Path, title: str = "") -> None:
    """acc(Δt) and its fitted line, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    dt = np.asarray(result["dt_s"])
    figure, axes = plt.subplots(figsize=(6, 4), dpi=100)
    axes.plot(dt, result["acc_curve"], label="acc(Δt)")
    axes.plot(dt, result["a"] * dt + result["b"], "--",
              label=f"fit: {result['a']:.2f} Δt + {result['b']:.2f}")
    axes.set_xlabel("Δt (s)")
    axes.set_ylabel(f"accuracy within {result.get('tolerance', 0.05)} (%)")
    axes.set_ylim(0, 100)
    axes.grid(True, alpha=0.3)
    axes.legend()
    axes.set_title(title or f"force LSTM, acc(0) = {result['acc_at_0']:.1f} %")
    Path(png_path).parent.mkdir(parents=True, exist_ok=True)
    figure.tight_layout()
    figure.savefig(str(png_path))
    plt.close(figure)
