"""Evaluation-time scoring of ConnectorTrainer on hand-built logits and predictions."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from transformers import EvalPrediction

from bev_connector.training.trainer import (
    build_compute_metrics,
    first_token_class_scores,
    verdict_weighted_loss,
)

M = -100


def test_first_token_scores_read_the_position_before_the_first_answer_token():
    vocab, offset = 5, 2  # two injected tokens sit before the text in the model's output
    labels = torch.tensor([[M, M, 3, 4], [M, 2, M, M]])
    logits = torch.zeros(2, labels.shape[1] + offset, vocab)
    # Row 0: the first answer token (text position 2) is predicted by output position 2 + offset - 1 = 3.
    logits[0, 3] = torch.tensor([0.0, 2.0, 0.0, 1.0, 0.0])
    logits[0, 2] = torch.tensor([9.0, 0.0, 0.0, 0.0, 0.0])  # a neighbour that must not be read
    logits[1, 2] = torch.tensor([0.0, 0.0, 5.0, 0.0, 0.0])
    candidates = torch.tensor([[1, 3], [-1, -1]])
    scores = first_token_class_scores(logits, labels, candidates)
    log_z = math.log(math.exp(2.0) + math.exp(1.0) + 3.0)
    assert scores[0].tolist() == pytest.approx([2.0 - log_z, 1.0 - log_z])
    assert torch.isnan(scores[1]).all()


def test_first_token_scores_refuse_short_logits():
    with pytest.raises(ValueError, match="fewer than"):
        first_token_class_scores(torch.zeros(1, 2, 4), torch.tensor([[M, 1, 2]]), torch.tensor([[0, 1]]))


def test_compute_metrics_per_task_accuracy_and_majority_rate():
    predictions = np.array([[-1.0, -2.0], [-3.0, -0.5], [-1.0, -2.0], [np.nan, np.nan], [-2.0, -1.0]])
    meta = np.array([[0, 0], [0, 0], [2, 1], [1, 1], [2, 1]])  # (task index, class label)
    metrics = build_compute_metrics(("los", "availability", "blockage"))(EvalPrediction(predictions, meta))
    assert metrics["accuracy_los"] == 0.5 and metrics["majority_los"] == 1.0 and metrics["n_los"] == 2
    assert metrics["accuracy_blockage"] == 0.5 and metrics["n_blockage"] == 2
    assert "accuracy_availability" not in metrics  # its only row could not be scored
    assert metrics["macro_accuracy"] == 0.5
    assert "auc_los" not in metrics and "auc_blockage" not in metrics  # one class each: undefined


def test_compute_metrics_auc_ranks_the_verdict_margin_and_the_probe_logit():
    # LoS rows: margins log p(Yes) - log p(No) = -1, +2, +1, -2 for labels 0, 1, 0, 1; probe logits rank them right.
    predictions = np.array([[0.0, -1.0, -3.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 0.5], [0.0, -2.0, 1.0]])
    meta = np.array([[0, 0], [0, 1], [0, 0], [0, 1]])
    metrics = build_compute_metrics(("los",))(EvalPrediction(predictions, meta))
    # positives at margins 2 and -2, negatives at -1 and 1: 2 of the 4 pairs ordered right
    assert metrics["auc_los"] == 0.5 and metrics["accuracy_los"] == 0.5
    assert metrics["probe_auc_los"] == 1.0 and metrics["probe_accuracy_los"] == 0.75


def test_verdict_weighted_loss_on_hand_built_logits():
    # Two rows, vocab 3; the answer of row 0 is text positions 1..2, of row 1 position 2 only.
    labels = torch.tensor([[M, 1, 2], [M, M, 0]])
    logits = torch.zeros(2, 3, 3)
    logits[0, 0] = torch.tensor([0.0, math.log(3.0), 0.0])  # predicts position 1: p(1) = 3/5
    logits[0, 1] = torch.tensor([0.0, 0.0, 0.0])  # predicts position 2: p(2) = 1/3
    logits[1, 1] = torch.tensor([math.log(2.0), 0.0, 0.0])  # p(0) = 2/4
    first_0, second_0, first_1 = -math.log(3 / 5), -math.log(1 / 3), -math.log(1 / 2)
    plain = (first_0 + second_0 + first_1) / 3
    weighted = (4 * first_0 + second_0 + 4 * first_1) / 9
    assert verdict_weighted_loss(logits, labels, 1.0).item() == pytest.approx(plain, rel=1e-6)
    assert verdict_weighted_loss(logits, labels, 4.0).item() == pytest.approx(weighted, rel=1e-6)


def test_verdict_weighted_loss_at_weight_one_is_the_models_own_loss():
    from injection_helpers import ANSWERS, INSTRUCTIONS, TINY_CONNECTOR, bev_batch

    from bev_connector import attach, encode_examples
    from bev_connector.backbones.tiny_models import build_tiny_backbone

    backbone, tokenizer = build_tiny_backbone("llama")
    torch.manual_seed(0)
    model = attach(backbone, tokenizer=tokenizer, **TINY_CONNECTOR)
    text = encode_examples(
        tokenizer, INSTRUCTIONS, ANSWERS, num_injected_tokens=model.config.num_injected_tokens
    )
    out = model(**text, **bev_batch(model.config, batch=len(INSTRUCTIONS)))
    assert verdict_weighted_loss(out.logits, out.labels, 1.0).item() == pytest.approx(
        out.loss.item(), rel=1e-5
    )
