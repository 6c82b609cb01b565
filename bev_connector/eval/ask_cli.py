"""`bev-connector ask`: answer one instruction for one sample with a trained connector, with its latency."""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--connector", required=True, help="trained connector folder (or Hub id)")
    parser.add_argument("--dataset", required=True, help="dataset folder written by `bev-connector simulate`")
    parser.add_argument("--sample-id", required=True, help="sample to ask about: episode/frame/task/template")
    parser.add_argument("--instruction", default=None, help="question to ask (default: the sample's own)")
    parser.add_argument("--task", default=None, help="task to parse the answer for (default: the sample's)")
    parser.add_argument(
        "--backbone", default=None, help="backbone name (default: the one the connector names)"
    )
    parser.add_argument("--backbone-seed", type=int, default=0, help="seed of a tiny random backbone")
    parser.add_argument(
        "--dtype",
        default="float32",
        help="backbone weights' dtype: float32, bfloat16, float16, auto, or bfloat16_if_native (bfloat16 where "
        "the CPU or GPU multiplies it in hardware, e.g. to match a connector trained by the SmolLM2 recipe)",
    )
    parser.add_argument("--cache", default=None, help="feature cache name under DATASET/bev_cache/")
    parser.add_argument(
        "--num-helpers",
        type=int,
        default=None,
        help="share only the first N helpers (0 = the ego alone; at most the connector's max_agents - 1)",
    )
    parser.add_argument("--max-new-tokens", type=int, default=32, help="generation budget (>= 1, default 32)")
    parser.add_argument("--repeat", type=int, default=1, help="ask N times and report the latency statistics")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of text")


def _check_arguments(args: argparse.Namespace) -> None:
    """Refuse bad values before the backbone is loaded, naming the flag and what it takes."""
    from ..tasks import TASKS

    if args.repeat < 1:
        raise ValueError(f"--repeat must be >= 1, got {args.repeat}")
    if args.max_new_tokens < 1:
        raise ValueError(f"--max-new-tokens must be >= 1, got {args.max_new_tokens}")
    if args.num_helpers is not None and args.num_helpers < 0:
        raise ValueError(
            f"--num-helpers must be from 0 (the ego alone) to the connector's max_agents - 1 (the ego itself "
            f"cannot be masked), got {args.num_helpers}"
        )
    if args.task is not None and args.task not in TASKS:
        raise ValueError(f"--task must be one of {', '.join(TASKS)}, got {args.task!r}")
    if not Path(args.dataset).is_dir():
        raise FileNotFoundError(f"--dataset {args.dataset}: no such folder (a `bev-connector simulate` output)")
    parts = args.sample_id.split("/")
    if len(parts) != 4 or not all(parts):
        raise ValueError(f"--sample-id must look like episode/frame/task/template (e.g. 0/3/los/1), got {args.sample_id!r}")


def run(args: argparse.Namespace) -> int:
    from .predict import check_num_helpers, load_connector_model, load_sample, predict

    _check_arguments(args)
    model, tokenizer = load_connector_model(args.connector, args.backbone, args.backbone_seed, args.dtype)
    check_num_helpers(args.num_helpers, model.config, flag="--num-helpers")
    sample = load_sample(args.dataset, args.sample_id, model.config, args.cache, args.num_helpers)
    predictions = [
        predict(
            model,
            sample,
            args.instruction,
            tokenizer=tokenizer,
            task=args.task,
            max_new_tokens=args.max_new_tokens,
        )
        for _ in range(args.repeat)
    ]
    answer = predictions[0]
    latencies = [p.latency_s for p in predictions]
    result = {
        "sample_id": args.sample_id,
        "split": sample["split"],
        "weather": sample["weather"],
        "instruction": answer.instruction,
        "answer": answer.text,
        "label": answer.label,
        "task": answer.task,
        "truth": {"label": int(sample["label"]), "answer": sample["answer"]},
        "latency_s": latencies[0],
        "latency_median_s": statistics.median(latencies),
        "num_queries": len(latencies),
        "helpers_shared": int(sample["agent_mask"][1:].sum()),
        "backbone_dtype": str(next(model.backbone.parameters()).dtype).removeprefix("torch."),
    }
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    verdict = {None: "unparsed", 0: "no", 1: "yes"}[answer.label]
    print(
        f"sample      {args.sample_id} ({sample['split']}, {sample['weather']}, {result['helpers_shared']} helpers)"
    )
    print(f"instruction {answer.instruction}")
    print(f"answer      {answer.text}")
    print(f"verdict     {verdict} (truth: {'yes' if int(sample['label']) else 'no'}; {sample['answer']})")
    timing = f"latency     {latencies[0]:.3f} s"
    if len(latencies) > 1:
        timing += f" first, {statistics.median(latencies):.3f} s median of {len(latencies)}"
    print(timing)
    return 0
