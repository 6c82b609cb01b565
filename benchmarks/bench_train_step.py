"""Time one connector-training step, split into connector and frozen-LLM forward / backward.

    OMP_NUM_THREADS=1 python benchmarks/bench_train_step.py                       # SmolLM2-135M, synthetic BEV
    OMP_NUM_THREADS=1 python benchmarks/bench_train_step.py --dataset_dir DIR     # real samples + feature cache
    python benchmarks/bench_train_step.py --dataset_dir DIR --backbone_dtype bfloat16_if_native --attn_implementation eager
    python benchmarks/bench_train_step.py --backbone tiny:llama --steps 3          # quick check

One step is cut where the connector hands its tokens to the LLM:
  1. connector forward: `BevInjectedModel.build_inputs` (connector + embedding lookup + assembly),
  2. LLM forward: the frozen backbone on the assembled `inputs_embeds` (a detached leaf that requires grad),
  3. LLM backward: `loss.backward()` down to that leaf (no parameter gradients: the backbone is frozen),
  4. connector backward: the leaf's gradient pushed through the connector,
  5. optimizer: AdamW step over the connector's parameters.
The LLM's vocabulary projection runs on the answer span only (`logits_to_keep`, as `BevInjectedModel.forward`
does with labels). It also times the fused step (`model(**batch).loss.backward()` + step, what the Trainer runs)
to check the sum, and the same step with the projection on every position (`logits_to_keep=0`, the backbone's
default) as the baseline of that cut, and the fused step and a no-grad forward (what the test scoring runs)
without the cached prompt opening (`cache_prompt_opening = False`, `bev_connector.prefix_cache`), alternating
with the cached ones in the same loop.
Timings are medians over `--steps` after `--warmup` steps. Prints a JSON summary.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

import torch  # noqa: E402

from bev_connector import attach  # noqa: E402
from bev_connector.backbones.loading import load_backbone  # noqa: E402
from bev_connector.data.collator import METADATA_KEYS, BevDataCollator  # noqa: E402
from bev_connector.injection import logits_span  # noqa: E402
from bev_connector.prompting import encode_examples  # noqa: E402
from bev_connector.tasks import IGNORE_INDEX, answer_for, instruction_for  # noqa: E402

# the demo's connector: the SmolLM2 recipe's sizes and link segment, the small preset's max-pooled helpers
CONNECTOR = dict(num_frames=3, num_query_tokens=8, ego_token_grid=2, qformer_hidden_size=128,
                 qformer_num_hidden_layers=2, qformer_num_attention_heads=4, qformer_intermediate_size=256,
                 helper_fusion="max", use_link_geometry=True)  # fmt: skip
SYSTEM_PROMPT = "You predict the RSU-to-vehicle radio link from bird's-eye-view features."


def synthetic_items(tokenizer, config, batch_size: int, seed: int) -> list[dict]:
    """Items shaped like `BevInstructionDataset`'s: real instructions and answers, random BEV features."""
    generator = torch.Generator().manual_seed(seed)
    tasks = ["los", "availability", "blockage"]
    instructions = [instruction_for(tasks[i % 3], i) for i in range(batch_size)]
    answers = [answer_for(tasks[i % 3], i % 2) for i in range(batch_size)]
    encoding = encode_examples(
        tokenizer, instructions, answers, num_injected_tokens=config.num_injected_tokens, system=SYSTEM_PROMPT
    )
    a, t, c, h, w = (
        config.max_agents,
        config.num_frames,
        config.bev_channels,
        config.bev_height,
        config.bev_width,
    )
    items = []
    for i in range(batch_size):
        keep = encoding["attention_mask"][i].bool()
        labels = encoding["labels"][i][keep]
        poses = torch.zeros(a, t, 6)
        poses[:, :, :2] = torch.randn(a, 1, 2, generator=generator) * 20.0
        items.append({
            "input_ids": encoding["input_ids"][i][keep],
            "prompt_length": int((labels == IGNORE_INDEX).long().cumprod(0).sum()),
            "instruction_input_ids": torch.tensor(tokenizer(instructions[i])["input_ids"]),
            "bev": torch.randn(a, t, c, h, w, generator=generator).half(),
            "poses": poses,
            "agent_mask": torch.ones(a, dtype=torch.bool),
            "rsu_position": torch.tensor([10.0, 5.0, 6.0]),
        })  # fmt: skip
    return items


def dataset_items(args, tokenizer, config) -> list[dict]:
    from bev_connector.data.dataset import BevInstructionDataset

    dataset = BevInstructionDataset(
        args.dataset_dir, "train", tokenizer, config, cache=args.cache_name, system_prompt=SYSTEM_PROMPT
    )
    return [dataset[i] for i in range(min(args.batch_size, len(dataset)))]


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--backbone", default="smollm2")
    parser.add_argument("--dataset_dir", default=None, help="use real samples + cache instead of random BEV")
    parser.add_argument(
        "--cache_name", default=None, help="feature cache under DIR/bev_cache/ (default: the only one there)"
    )
    parser.add_argument("--batch_size", type=int, default=8)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--threads", type=int, default=int(os.environ.get("OMP_NUM_THREADS", "1")))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--backbone_dtype", default="float32", help="dtype of the frozen backbone (float32 or bfloat16)"
    )
    parser.add_argument(
        "--attn_implementation",
        default=None,
        help="the backbone's attention kernels: sdpa (default) or eager",
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)

    start = time.perf_counter()
    backbone, tokenizer = load_backbone(
        args.backbone, dtype=args.backbone_dtype, attn_implementation=args.attn_implementation
    )
    load_seconds = time.perf_counter() - start
    if args.dataset_dir:
        from bev_connector.data.dataset import connector_fields_from_cache, open_feature_cache

        fields = {
            **connector_fields_from_cache(open_feature_cache(args.dataset_dir, args.cache_name)),
            **CONNECTOR,
        }
    else:
        fields = {"bev_channels": 32, "bev_height": 64, "bev_width": 64, **CONNECTOR}
    model = attach(backbone, tokenizer=tokenizer, **fields)
    model.train()
    config = model.config
    items = dataset_items(args, tokenizer, config) if args.dataset_dir else synthetic_items(
        tokenizer, config, args.batch_size, args.seed
    )  # fmt: skip
    batch = BevDataCollator(pad_token_id=int(tokenizer.pad_token_id))(items)
    batch = {k: v for k, v in batch.items() if k not in METADATA_KEYS}
    optimizer = torch.optim.AdamW(
        [p for p in model.parameters() if p.requires_grad], lr=1e-4, weight_decay=0.05
    )

    split: dict[str, list[float]] = {k: [] for k in ("connector_forward", "llm_forward", "llm_backward",
                                                     "connector_backward", "optimizer_step", "split_total")}  # fmt: skip
    fused: list[float] = []
    fused_full: list[float] = []
    fused_uncached: list[float] = []
    scoring: dict[bool, list[float]] = {True: [], False: []}
    losses: dict[bool, float] = {}
    clock = time.perf_counter
    for step in range(args.warmup + args.steps):
        optimizer.zero_grad(set_to_none=True)
        t0 = clock()
        assembled, _ = model.build_inputs(
            batch["input_ids"], batch["attention_mask"], batch["bev"], batch["poses"], batch["agent_mask"],
            batch["instruction_input_ids"], batch["instruction_attention_mask"], batch["labels"],
            rsu_position=batch["rsu_position"],
        )  # fmt: skip
        t1 = clock()
        leaf = assembled.inputs_embeds.detach().requires_grad_(True)
        keep = logits_span(assembled.labels)  # the LM head on the answer span, as the wrapper's forward does
        out = model.backbone(
            inputs_embeds=leaf, attention_mask=assembled.attention_mask, position_ids=assembled.position_ids,
            labels=assembled.labels[:, -keep:], logits_to_keep=keep,
        )  # fmt: skip
        t2 = clock()
        out.loss.backward()
        t3 = clock()
        assembled.inputs_embeds.backward(leaf.grad)
        t4 = clock()
        optimizer.step()
        t5 = clock()
        optimizer.zero_grad(set_to_none=True)
        model(**batch).loss.backward()
        optimizer.step()
        t6 = clock()
        optimizer.zero_grad(set_to_none=True)
        model(**batch, logits_to_keep=0).loss.backward()  # the LM head on every position
        optimizer.step()
        t7 = clock()
        optimizer.zero_grad(set_to_none=True)
        model.cache_prompt_opening = False
        model(**batch).loss.backward()
        optimizer.step()
        t8 = clock()
        for cached in (True, False):
            model.cache_prompt_opening = cached
            started = clock()
            with torch.no_grad():
                losses[cached] = float(model(**batch).loss)
            if step >= args.warmup:
                scoring[cached].append(clock() - started)
        model.cache_prompt_opening = True
        if step >= args.warmup:
            for key, value in zip(split, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4, t5 - t0), strict=True):
                split[key].append(value)
            fused.append(t6 - t5)
            fused_full.append(t7 - t6)
            fused_uncached.append(t8 - t7)
    frozen = [p for p in model.backbone.parameters()]
    summary = {
        "backbone": args.backbone,
        "backbone_dtype": str(next(backbone.parameters()).dtype).removeprefix("torch."),
        "attn_implementation": backbone.config._attn_implementation,
        "device": "cpu",
        "threads": args.threads,
        "batch_size": len(items),
        "sequence_length": int(assembled.inputs_embeds.shape[1]),
        "injected_tokens": config.num_injected_tokens,
        "bev_shape": list(batch["bev"].shape),
        "connector_parameters": sum(p.numel() for p in model.connector.parameters()),
        "backbone_parameters": sum(p.numel() for p in frozen),
        "backbone_grads_allocated": any(p.grad is not None for p in frozen),
        "backbone_load_seconds": round(load_seconds, 2),
        "median_seconds": {k: round(statistics.median(v), 4) for k, v in split.items()},
        "median_fused_step_seconds": round(statistics.median(fused), 4),
        "samples_per_second_fused": round(len(items) / statistics.median(fused), 2),
        "logits_positions": keep,
        "median_fused_full_logits_step_seconds": round(statistics.median(fused_full), 4),
        "full_logits_over_answer_span_time": round(
            statistics.median(fused_full) / statistics.median(fused), 3
        ),
        "prompt_opening_tokens": max(model.opening_cache.lengths(), default=0),
        "median_fused_uncached_opening_step_seconds": round(statistics.median(fused_uncached), 4),
        "uncached_over_cached_opening_step_time": round(
            statistics.median(fused_uncached) / statistics.median(fused), 3
        ),
        "median_no_grad_forward_seconds": {
            "cached_opening": round(statistics.median(scoring[True]), 4),
            "uncached_opening": round(statistics.median(scoring[False]), 4),
        },
        "no_grad_loss_cached_minus_uncached": losses[True] - losses[False],
        "steps_timed": args.steps,
    }
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
