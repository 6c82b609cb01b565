"""Non-LLM baseline heads learn a synthetic problem, keep their shapes and repeat with their seed."""

from __future__ import annotations

import pytest
import torch

from bev_connector.backbones.loading import has_native_bfloat16
from bev_connector.configuration_bev_connector import BevConnectorConfig
from bev_connector.eval.baselines import (
    EGO_LLM_BASELINES,
    HeadTrainingArguments,
    SequenceHead,
    SequenceHeadConfig,
    majority_label,
    predict_labels,
    predict_logits,
    train_sequence_head,
)

FRAMES, CHANNELS, SIZE = 3, 4, 16


def _moving_blob(num_samples: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Noise maps with a bright 4x4 blob moving 4 cells per frame; label 1 = it moves right (towards high columns)."""
    generator = torch.Generator().manual_seed(seed)
    bev = 0.5 * torch.randn(num_samples, FRAMES, CHANNELS, SIZE, SIZE, generator=generator)
    labels = torch.randint(0, 2, (num_samples,), generator=generator)
    for index in range(num_samples):
        row = int(torch.randint(0, SIZE - 4, (1,), generator=generator))
        start = int(torch.randint(0, 5, (1,), generator=generator))
        columns = [start, start + 4, start + 8]
        if labels[index] == 0:
            columns = columns[::-1]
        for frame, column in enumerate(columns):
            bev[index, frame, 0, row : row + 4, column : column + 4] += 3.0
    return bev.half(), labels  # the feature cache stores float16


@pytest.fixture(scope="module")
def splits():
    return _moving_blob(256, seed=0), _moving_blob(64, seed=1), _moving_blob(128, seed=2)


@pytest.mark.parametrize("kind", ["lstm", "gru", "transformer"])
def test_head_learns_a_learnable_problem(kind, splits):
    (train_bev, train_labels), (val_bev, val_labels), (test_bev, test_labels) = splits
    config = SequenceHeadConfig(
        kind=kind, in_channels=CHANNELS, num_frames=FRAMES, stem_channels=16, hidden_size=32
    )
    trained = train_sequence_head(
        config, train_bev, train_labels, val_bev, val_labels, HeadTrainingArguments(seed=0, max_epochs=25)
    )
    accuracy = (torch.tensor(predict_labels(trained.model, test_bev)) == test_labels).float().mean().item()
    # chance is 0.5 (balanced labels); a head that learned the motion direction gets nearly all right.
    assert accuracy >= 0.85, (kind, accuracy, trained.history[-1])
    assert trained.history and 0 <= trained.best_epoch < len(trained.history)


def test_depths_and_output_shape_follow_the_paper():
    for kind, layers in (("lstm", 3), ("gru", 3), ("transformer", 4)):
        head = SequenceHead(SequenceHeadConfig(kind=kind, in_channels=CHANNELS, num_frames=FRAMES))
        assert head.config.num_layers == layers
        assert head(torch.randn(5, FRAMES, CHANNELS, SIZE, SIZE)).shape == (5, 2)
    assert len(SequenceHead(SequenceHeadConfig("transformer", CHANNELS, FRAMES)).sequence.layers) == 4
    assert SequenceHead(SequenceHeadConfig("lstm", CHANNELS, FRAMES)).sequence.num_layers == 3


def test_bad_shapes_and_configs_are_refused():
    head = SequenceHead(SequenceHeadConfig(kind="gru", in_channels=CHANNELS, num_frames=FRAMES))
    with pytest.raises(ValueError, match="bev"):
        head(torch.randn(2, CHANNELS, SIZE, SIZE))
    with pytest.raises(ValueError, match="channels"):
        head(torch.randn(2, FRAMES, CHANNELS + 1, SIZE, SIZE))
    with pytest.raises(ValueError, match="kind"):
        SequenceHeadConfig(kind="mlp", in_channels=CHANNELS, num_frames=FRAMES)
    with pytest.raises(ValueError, match="labels"):
        train_sequence_head(
            SequenceHeadConfig("gru", CHANNELS, FRAMES),
            torch.randn(4, FRAMES, CHANNELS, SIZE, SIZE),
            torch.tensor([0, 1, 2, 0]),
            torch.randn(2, FRAMES, CHANNELS, SIZE, SIZE),
            torch.tensor([0, 1]),
        )


def test_training_repeats_with_its_seed(splits):
    (train_bev, train_labels), (val_bev, val_labels), _ = splits
    config = SequenceHeadConfig(
        kind="gru", in_channels=CHANNELS, num_frames=FRAMES, stem_channels=8, hidden_size=16
    )

    def run(seed: int) -> SequenceHead:
        arguments = HeadTrainingArguments(seed=seed, max_epochs=2)
        return train_sequence_head(
            config, train_bev[:64], train_labels[:64], val_bev, val_labels, arguments
        ).model

    first, again, other = run(0), run(0), run(1)
    for name, tensor in first.state_dict().items():
        assert torch.equal(tensor, again.state_dict()[name]), name
    assert any(not torch.equal(t, other.state_dict()[n]) for n, t in first.state_dict().items())


def test_training_on_rows_of_a_window_table_is_training_on_the_copied_windows(splits):
    """`train_rows` / `validation_rows` let examples share a window without copying it: same draws, same head."""
    (train_bev, train_labels), (val_bev, val_labels), _ = splits
    config = SequenceHeadConfig(kind="gru", in_channels=CHANNELS, num_frames=FRAMES, stem_channels=8, hidden_size=16)
    rows = torch.tensor([5, 3, 3, 60, 7, 5, 11, 42] * 4)  # 32 examples over 6 windows, some read twice
    val_rows = torch.tensor([0, 2, 2, 9])
    arguments = HeadTrainingArguments(seed=0, max_epochs=2, batch_size=8)
    copied = train_sequence_head(
        config, train_bev[rows], train_labels[rows], val_bev[val_rows], val_labels[val_rows], arguments
    )
    shared = train_sequence_head(
        config, train_bev, train_labels[rows], val_bev, val_labels[val_rows], arguments,
        train_rows=rows, validation_rows=val_rows,
    )  # fmt: skip
    for name, tensor in copied.model.state_dict().items():
        assert torch.equal(tensor, shared.model.state_dict()[name]), name
    assert copied.history == shared.history
    with pytest.raises(ValueError, match="train rows must index"):
        train_sequence_head(config, train_bev[:4], train_labels[:2], val_bev, val_labels, train_rows=torch.tensor([0, 9]))
    with pytest.raises(ValueError, match=r"labels must be \[N\] with N=2"):
        train_sequence_head(config, train_bev, train_labels[:3], val_bev, val_labels, train_rows=torch.tensor([0, 1]))


def test_bfloat16_heads_compute_what_float32_heads_do_and_learn(splits):
    (train_bev, train_labels), (val_bev, val_labels), (test_bev, test_labels) = splits
    shape = dict(kind="lstm", in_channels=CHANNELS, num_frames=FRAMES, stem_channels=16, hidden_size=32)
    torch.manual_seed(0)
    exact = SequenceHead(SequenceHeadConfig(**shape)).eval()
    rounded = SequenceHead(SequenceHeadConfig(**shape, compute_dtype="bfloat16")).eval()
    rounded.load_state_dict(exact.state_dict())
    assert rounded.autocast_dtype == torch.bfloat16 and exact.autocast_dtype is None
    with torch.no_grad():
        reference, logits = exact(test_bev[:32]), rounded(test_bev[:32])
    assert logits.dtype == torch.float32
    # the classifier itself runs in float32, so the margin (the head's score) is not rounded to bfloat16
    seen = []
    handle = rounded.classifier.register_forward_hook(
        lambda _m, args, out: seen.append((args[0].dtype, out.dtype))
    )
    with torch.no_grad():
        rounded(test_bev[:2])
    handle.remove()
    assert seen == [(torch.float32, torch.float32)]
    # same weights, products rounded to bfloat16's 8 bits: close, not equal
    assert not torch.equal(logits, reference)
    torch.testing.assert_close(logits, reference, atol=0.05, rtol=0.05)
    assert all(p.dtype == torch.float32 for p in rounded.parameters())

    trained = train_sequence_head(
        SequenceHeadConfig(**shape, compute_dtype="bfloat16"), train_bev, train_labels, val_bev, val_labels,
        HeadTrainingArguments(seed=0, max_epochs=25),
    )  # fmt: skip
    accuracy = (torch.tensor(predict_labels(trained.model, test_bev)) == test_labels).float().mean().item()
    assert accuracy >= 0.85, accuracy
    assert trained.summary()["computed_in"] == "bfloat16"

    native = SequenceHead(SequenceHeadConfig(**shape, compute_dtype="bfloat16_if_native"))
    assert native.autocast_dtype == (torch.bfloat16 if has_native_bfloat16() else None)
    with pytest.raises(ValueError, match="compute_dtype must be one of"):
        SequenceHeadConfig(**shape, compute_dtype="float16")


def test_ego_llm_baselines_are_valid_connector_configs():
    for name, overrides in EGO_LLM_BASELINES.items():
        config = BevConnectorConfig(**overrides)
        assert config.use_helpers is False, name
    assert {overrides["modality"] for overrides in EGO_LLM_BASELINES.values()} == {
        "camera+lidar",
        "camera",
        "lidar",
    }


def test_majority_label():
    assert majority_label([1, 1, 0]) == 1
    assert majority_label([0, 1]) == 0


def test_logits_of_rows_gathered_a_batch_at_a_time_equal_those_of_the_copied_rows():
    torch.manual_seed(0)
    head = SequenceHead(SequenceHeadConfig(kind="lstm", in_channels=CHANNELS, num_frames=FRAMES))
    bev, _ = _moving_blob(7, seed=3)
    rows = torch.tensor([4, 0, 4, 6, 1, 1, 2, 5, 3])  # shared and repeated windows, out of order
    gathered = predict_logits(head, bev, batch_size=4, rows=rows)
    assert gathered.shape == (9, 2)
    assert torch.allclose(gathered, predict_logits(head, bev[rows], batch_size=4), atol=1e-6)
