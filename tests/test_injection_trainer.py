"""The stock transformers Trainer drives a BevInjectedModel: checkpointing reaches the backbone, which stays frozen."""

from __future__ import annotations

import torch
from injection_helpers import ANSWERS, INSTRUCTIONS, TINY_CONNECTOR, bev_batch, checksum
from transformers import Trainer, TrainingArguments

from bev_connector import attach, encode_examples
from bev_connector.tiny_models import build_tiny_backbone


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
