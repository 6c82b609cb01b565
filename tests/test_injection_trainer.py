"""The stock transformers Trainer drives a BevInjectedModel: checkpointing reaches the backbone, which stays frozen."""

from __future__ import annotations

import torch
from injection_helpers import (
    ANSWERS,
    INSTRUCTIONS,
    TINY_CONNECTOR,
    bev_batch,
    checksum,
    lm_head_input_and_output,
)
from transformers import Trainer, TrainingArguments

from bev_connector import attach, encode_examples
from bev_connector.backbones.tiny_models import build_tiny_backbone


def test_trainer_with_activation_checkpointing_trains_the_connector_only(tmp_path):
    backbone, tokenizer = build_tiny_backbone("gpt2")  # dropout 0.1 in its config: must stay off
    torch.manual_seed(0)
    model = attach(backbone, tokenizer=tokenizer, **TINY_CONNECTOR)
    text = encode_examples(
        tokenizer, INSTRUCTIONS * 4, ANSWERS * 4, num_injected_tokens=model.config.num_injected_tokens
    )
    bev = bev_batch(model.config, batch=8)
    rows = [{**{k: v[i] for k, v in text.items()}, **{k: v[i] for k, v in bev.items()}} for i in range(8)]
    backbone_before, connector_before = checksum(model.backbone), checksum(model.connector)
    args = TrainingArguments(
        output_dir=str(tmp_path),
        per_device_train_batch_size=4,
        max_steps=3,
        learning_rate=1e-3,
        remove_unused_columns=False,  # the BEV tensors are not arguments of the backbone
        activation_checkpointing=True,
        save_strategy="no",
        report_to=[],
        use_cpu=True,
        disable_tqdm=True,
    )
    collate = lambda items: {k: torch.stack([item[k] for item in items]) for k in items[0]}  # noqa: E731
    Trainer(model=model, args=args, train_dataset=rows, data_collator=collate).train()
    assert model.is_gradient_checkpointing
    assert not any(m.training for m in model.backbone.modules() if isinstance(m, torch.nn.Dropout))
    assert checksum(model.backbone) == backbone_before
    assert checksum(model.connector) != connector_before


def test_connector_trainer_scores_validation_verdicts_with_float32_logits(tmp_path):
    from bev_connector.training.trainer import ConnectorTrainer, first_token_class_scores

    backbone, tokenizer = build_tiny_backbone("llama", seed=0)
    torch.manual_seed(0)
    model = attach(backbone.to(torch.bfloat16), tokenizer=tokenizer, **TINY_CONNECTOR)
    text = encode_examples(
        tokenizer, INSTRUCTIONS * 2, ANSWERS * 2, num_injected_tokens=model.config.num_injected_tokens
    )
    batch = {**text, **bev_batch(model.config, batch=4)}
    batch["task_index"] = torch.tensor([0, 2, 0, 2])
    batch["class_label"] = torch.tensor([1, 0, 1, 0])
    candidates = torch.tensor([[5, 7], [-1, -1], [9, 11]])  # arbitrary token ids of class 0 / class 1
    args = TrainingArguments(output_dir=str(tmp_path), report_to=[], use_cpu=True, disable_tqdm=True)
    trainer = ConnectorTrainer(model=model, args=args, candidate_token_ids=candidates)
    head = model.backbone.get_output_embeddings()
    _, scores, _ = trainer.prediction_step(model, dict(batch), prediction_loss_only=False)
    assert not head._forward_hooks  # the float32 projection is gone after the step

    inputs = {k: v for k, v in batch.items() if k not in ("task_index", "class_label")}
    hidden, logits, outputs = lm_head_input_and_output(model.eval(), inputs)
    assert logits.dtype == torch.bfloat16
    float32_logits = hidden.float() @ head.weight.float().T
    expected = first_token_class_scores(float32_logits, outputs.labels, candidates[batch["task_index"]])
    rounded = first_token_class_scores(logits, outputs.labels, candidates[batch["task_index"]])
    assert torch.allclose(scores, expected, atol=1e-5)
    assert (scores - rounded).abs().max() > 1e-4  # what bfloat16 logits would have given instead
