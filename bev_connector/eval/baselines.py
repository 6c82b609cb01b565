"""The paper's baselines: ego-only LLMs (connector configs) and non-LLM sequence heads trained from scratch.

Ego-only LLM baselines are BEV-injection connectors that ignore the helpers (`use_helpers=False`) and read BEV
features encoded from one modality: `EGO_LLM_BASELINES` maps each to its connector-config overrides, and the
experiment runner trains them with the same recipe as the full model.

The non-LLM baselines (a 3-layer LSTM, a 3-layer GRU, a 4-layer Transformer encoder) read the same ego inputs as
the ego-only LLM: the cached camera+LiDAR BEV features of the ego over the temporal window. A small convolutional
stem shared across frames turns each frame's map `[C, H, W]` into one vector; the sequence model runs over the
`T` vectors; a linear layer gives two logits. One head per task, trained from scratch with AdamW and early
stopping on the validation loss.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import torch
from torch import nn
from torch.nn import functional as F
from tqdm.auto import tqdm

# Connector-config overrides of the ego-only LLM baselines of Table I, keyed by the runner's system name.
EGO_LLM_BASELINES: dict[str, dict] = {
    "ego_llm_img_lidar": {"use_helpers": False, "modality": "camera+lidar"},
    "ego_llm_lidar": {"use_helpers": False, "modality": "lidar"},
    "ego_llm_image": {"use_helpers": False, "modality": "camera"},
}
SEQUENCE_HEAD_KINDS = ("lstm", "gru", "transformer")
# The paper's depths: 3-layer LSTM, 3-layer GRU, 4-layer Transformer encoder.
DEFAULT_NUM_LAYERS = {"lstm": 3, "gru": 3, "transformer": 4}
HEAD_COMPUTE_DTYPES = ("float32", "bfloat16", "bfloat16_if_native")


@dataclass
class SequenceHeadConfig:
    """Shape of a non-LLM baseline head.

    Args:
        kind: `lstm`, `gru` or `transformer`.
        in_channels: channels `C` of the BEV maps it reads.
        num_frames: frames `T` of the window (the Transformer's position table).
        stem_channels: channels of the shared per-frame conv stem.
        pooled_grid: the stem pools each map to `g x g` cells before flattening.
        hidden_size: width of the sequence model.
        num_layers: layers of the sequence model; `None` takes the paper's depth for `kind`.
        num_heads: attention heads of the Transformer encoder.
        dropout: dropout in the sequence model and before the classifier.
        compute_dtype: what the head computes in: `"float32"`, `"bfloat16"` (autocast; weights and optimizer
            state stay float32) or `"bfloat16_if_native"` (bfloat16 where the CPU or GPU multiplies it in hardware,
            `backbones.loading.has_native_bfloat16`, else float32). On a 2-core CPU with AMX a training step of
            batch 32 takes about half the float32 time (`benchmarks/bench_head_step.py`); the stem's convolutions
            dominate it.
    """

    kind: str
    in_channels: int
    num_frames: int
    stem_channels: int = 32
    pooled_grid: int = 4
    hidden_size: int = 64
    num_layers: int | None = None
    num_heads: int = 4
    dropout: float = 0.1
    compute_dtype: str = "float32"

    def __post_init__(self) -> None:
        if self.compute_dtype not in HEAD_COMPUTE_DTYPES:
            raise ValueError(
                f"SequenceHeadConfig.compute_dtype must be one of {HEAD_COMPUTE_DTYPES}, got {self.compute_dtype!r}"
            )
        if self.kind not in SEQUENCE_HEAD_KINDS:
            raise ValueError(
                f"SequenceHeadConfig.kind must be one of {SEQUENCE_HEAD_KINDS}, got {self.kind!r}"
            )
        if self.num_layers is None:
            self.num_layers = DEFAULT_NUM_LAYERS[self.kind]
        for name in (
            "in_channels",
            "num_frames",
            "stem_channels",
            "pooled_grid",
            "hidden_size",
            "num_layers",
        ):
            value = getattr(self, name)
            if not isinstance(value, int) or value <= 0:
                raise ValueError(f"SequenceHeadConfig.{name} must be a positive integer, got {value!r}")
        if self.kind == "transformer" and self.hidden_size % self.num_heads:
            raise ValueError(
                f"SequenceHeadConfig.num_heads={self.num_heads} must divide hidden_size={self.hidden_size}"
            )


class FrameStem(nn.Module):
    """Per-frame conv stem shared by all frames: `[N, C, H, W] -> [N, hidden_size]`."""

    def __init__(self, in_channels: int, channels: int, pooled_grid: int, hidden_size: int) -> None:
        super().__init__()
        self.features = nn.Sequential(
            nn.Conv2d(in_channels, channels, 3, stride=2, padding=1, bias=False),
            nn.BatchNorm2d(channels),
            nn.ReLU(inplace=True),
            nn.Conv2d(channels, channels, 3, stride=2, padding=1, bias=False),
            nn.BatchNorm2d(channels),
            nn.ReLU(inplace=True),
            nn.AdaptiveAvgPool2d(pooled_grid),
            nn.Flatten(),
        )
        self.project = nn.Linear(channels * pooled_grid * pooled_grid, hidden_size)

    def forward(self, maps: torch.Tensor) -> torch.Tensor:
        return self.project(self.features(maps))


class SequenceHead(nn.Module):
    """A non-LLM baseline: shared conv stem per frame, a sequence model over the window, two logits.

    `forward(bev)` takes `bev [B, T, C, H, W]` (the ego's window, oldest frame first) and returns `[B, 2]` float32
    logits. All three read out the output at the last frame of the window (the LSTM / GRU: their last layer's
    final state); the Transformer adds a learned position embedding per frame, since its attention is
    order-blind.
    """

    def __init__(self, config: SequenceHeadConfig) -> None:
        super().__init__()
        self.config = config
        hidden = config.hidden_size
        self.stem = FrameStem(config.in_channels, config.stem_channels, config.pooled_grid, hidden)
        recurrent_dropout = config.dropout if config.num_layers > 1 else 0.0
        if config.kind == "lstm":
            self.sequence = nn.LSTM(
                hidden, hidden, config.num_layers, batch_first=True, dropout=recurrent_dropout
            )
        elif config.kind == "gru":
            self.sequence = nn.GRU(
                hidden, hidden, config.num_layers, batch_first=True, dropout=recurrent_dropout
            )
        else:
            layer = nn.TransformerEncoderLayer(
                hidden, config.num_heads, 2 * hidden, config.dropout, batch_first=True, norm_first=True
            )
            self.sequence = nn.TransformerEncoder(layer, config.num_layers, enable_nested_tensor=False)
            self.position = nn.Parameter(torch.zeros(1, config.num_frames, hidden))
            nn.init.normal_(self.position, std=0.02)
        self.classifier = nn.Sequential(nn.Dropout(config.dropout), nn.Linear(hidden, 2))
        self.autocast_dtype = _autocast_dtype(config.compute_dtype)

    def forward(self, bev: torch.Tensor) -> torch.Tensor:
        if bev.ndim != 5:
            raise ValueError(f"bev must be [B, T, C, H, W], got shape {tuple(bev.shape)}")
        batch, frames, channels = bev.shape[:3]
        if channels != self.config.in_channels or frames != self.config.num_frames:
            raise ValueError(
                f"bev must have T={self.config.num_frames} frames and C={self.config.in_channels} channels, "
                f"got shape {tuple(bev.shape)}"
            )
        with torch.autocast(bev.device.type, self.autocast_dtype, enabled=self.autocast_dtype is not None):
            tokens = self.stem(bev.flatten(0, 1).float()).view(batch, frames, -1)
            if self.config.kind == "transformer":
                summary = self.sequence(tokens + self.position)[:, -1]
            else:
                outputs, _ = self.sequence(tokens)
                summary = outputs[:, -1]
        # the classifier outside autocast: bfloat16 logits near 4 are 1/32 apart, and the margin is the score
        return self.classifier(summary.float())


def _autocast_dtype(compute_dtype: str) -> torch.dtype | None:
    """The autocast dtype of a head's `compute_dtype` (resolved as a backbone dtype is), `None` for float32."""
    from ..backbones.loading import resolve_dtype

    dtype = resolve_dtype(compute_dtype)
    return None if dtype == torch.float32 else dtype


@dataclass
class HeadTrainingArguments:
    """Plain training loop of a sequence head: AdamW, cosine decay, early stopping on the validation loss."""

    seed: int = 0
    learning_rate: float = 1e-3
    weight_decay: float = 0.05
    batch_size: int = 32
    max_epochs: int = 40
    patience: int = 6
    class_balanced: bool = (
        False  # True: weight the loss by inverse class frequency (favours macro-F1 over accuracy)
    )

    def __post_init__(self) -> None:
        for name in ("batch_size", "max_epochs", "patience"):
            if getattr(self, name) <= 0:
                raise ValueError(
                    f"HeadTrainingArguments.{name} must be positive, got {getattr(self, name)!r}"
                )


@dataclass
class TrainedHead:
    """A trained sequence head with its training history (validation loss / accuracy per epoch)."""

    model: SequenceHead
    best_epoch: int
    history: list[dict] = field(default_factory=list)

    def summary(self) -> dict:
        dtype = self.model.autocast_dtype or torch.float32
        return {
            "config": asdict(self.model.config),
            "computed_in": str(dtype).removeprefix("torch."),
            "best_epoch": self.best_epoch,
            "history": self.history,
        }


def _check_split(bev: torch.Tensor, labels: torch.Tensor, name: str, rows: torch.Tensor | None = None) -> None:
    if bev.ndim != 5:
        raise ValueError(f"{name} bev must be [N, T, C, H, W], got shape {tuple(bev.shape)}")
    if rows is not None:
        if rows.ndim != 1 or rows.dtype != torch.long:
            raise ValueError(f"{name} rows must be a [N] int64 tensor, got {rows.dtype} of shape {tuple(rows.shape)}")
        if rows.numel() and not bool(((rows >= 0) & (rows < bev.shape[0])).all()):
            raise ValueError(f"{name} rows must index the {bev.shape[0]} windows of {name} bev")
    examples = bev.shape[0] if rows is None else rows.shape[0]
    if labels.ndim != 1 or labels.shape[0] != examples:
        raise ValueError(f"{name} labels must be [N] with N={examples}, got shape {tuple(labels.shape)}")
    if examples == 0:
        raise ValueError(f"{name} split is empty")
    if not bool(((labels == 0) | (labels == 1)).all()):
        raise ValueError(f"{name} labels must be 0 or 1")


@torch.no_grad()
def predict_logits(
    model: SequenceHead, bev: torch.Tensor, batch_size: int = 64, rows: torch.Tensor | None = None
) -> torch.Tensor:
    """Logits `[N, 2]` of `bev [N, T, C, H, W]` in eval mode; with `rows [N]`, of `bev[rows]`, gathered a batch at
    a time (samples that share a window are not copied out first)."""
    model.eval()
    if rows is None:
        return torch.cat([model(bev[start : start + batch_size]) for start in range(0, bev.shape[0], batch_size)])
    return torch.cat([model(bev[rows[start : start + batch_size]]) for start in range(0, len(rows), batch_size)])


def _loss_and_accuracy(
    model: SequenceHead,
    bev: torch.Tensor,
    labels: torch.Tensor,
    weight: torch.Tensor | None,
    rows: torch.Tensor | None = None,
) -> tuple:
    logits = predict_logits(model, bev, rows=rows)
    loss = F.cross_entropy(logits, labels, weight=weight).item()
    accuracy = (logits.argmax(-1) == labels).float().mean().item()
    return loss, accuracy


def train_sequence_head(
    config: SequenceHeadConfig,
    train_bev: torch.Tensor,
    train_labels: torch.Tensor,
    validation_bev: torch.Tensor,
    validation_labels: torch.Tensor,
    arguments: HeadTrainingArguments | None = None,
    description: str = "head",
    progress: bool = True,
    train_rows: torch.Tensor | None = None,
    validation_rows: torch.Tensor | None = None,
) -> TrainedHead:
    """Train one head from scratch; return the weights of the epoch with the lowest validation loss.

    Args:
        config: the head's shape.
        train_bev: `[N, T, C, H, W]` windows of the training split (any float dtype), or with `train_rows` the
            `[F, T, C, H, W]` table of windows the examples read.
        train_labels: `[N]` labels in {0, 1}.
        validation_bev, validation_labels: the same for the validation split (early stopping only).
        arguments: optimiser and stopping settings; the seed fixes initialisation and shuffling.
        description: label of the progress bar.
        progress: show the progress bar.
        train_rows, validation_rows: `[N]` int64, the row of the window table each example reads; batches are
            gathered from it, so examples that share a window (the tasks of one frame) need no copy of it. The
            same draws as passing `train_bev[train_rows]`.
    """
    arguments = arguments or HeadTrainingArguments()
    train_labels = train_labels.long()
    validation_labels = validation_labels.long()
    _check_split(train_bev, train_labels, "train", train_rows)
    _check_split(validation_bev, validation_labels, "validation", validation_rows)
    examples = train_labels.shape[0]
    torch.manual_seed(arguments.seed)
    generator = torch.Generator().manual_seed(arguments.seed)
    model = SequenceHead(config)
    counts = torch.bincount(train_labels, minlength=2).float()
    weight = (counts.sum() / (2.0 * counts.clamp(min=1.0))) if arguments.class_balanced else None
    optimizer = torch.optim.AdamW(
        model.parameters(), lr=arguments.learning_rate, weight_decay=arguments.weight_decay
    )
    steps_per_epoch = math.ceil(examples / arguments.batch_size)
    scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(
        optimizer, T_max=steps_per_epoch * arguments.max_epochs
    )
    best = (math.inf, 0, copy.deepcopy(model.state_dict()))
    history: list[dict] = []
    progress = tqdm(
        range(arguments.max_epochs), desc=f"train {description}", leave=False, disable=not progress
    )
    for epoch in progress:
        model.train()
        order = torch.randperm(examples, generator=generator)
        total = 0.0
        for start in range(0, order.numel(), arguments.batch_size):
            index = order[start : start + arguments.batch_size]
            if index.numel() < 2:  # BatchNorm needs two samples in training mode
                continue
            windows = train_bev[index if train_rows is None else train_rows[index]]
            loss = F.cross_entropy(model(windows), train_labels[index], weight=weight)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            scheduler.step()
            total += loss.item() * index.numel()
        validation_loss, validation_accuracy = _loss_and_accuracy(
            model, validation_bev, validation_labels, weight, validation_rows
        )
        history.append(
            {
                "epoch": epoch,
                "train_loss": total / examples,
                "validation_loss": validation_loss,
                "validation_accuracy": validation_accuracy,
            }
        )
        progress.set_postfix(val_loss=f"{validation_loss:.3f}", val_acc=f"{validation_accuracy:.3f}")
        if validation_loss < best[0]:
            best = (validation_loss, epoch, copy.deepcopy(model.state_dict()))
        elif epoch - best[1] >= arguments.patience:
            break
    model.load_state_dict(best[2])
    model.eval()
    return TrainedHead(model=model, best_epoch=best[1], history=history)


def predict_labels(model: SequenceHead, bev: torch.Tensor) -> list[int]:
    """Predicted labels `[N]` of `bev [N, T, C, H, W]`."""
    return predict_logits(model, bev).argmax(-1).tolist()


def majority_label(labels: Sequence[int]) -> int:
    """The most frequent training label (ties go to 0): the floor every learned system must beat."""
    ones = sum(int(label) for label in labels)
    return int(ones > len(labels) - ones)
