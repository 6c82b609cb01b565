"""Step time with glibc's default `malloc` against `bev_connector.malloc_tuning.keep_freed_memory()`, in fresh processes.

    OMP_NUM_THREADS=2 python benchmarks/bench_malloc_tuning.py --workload connector --rounds 3
    OMP_NUM_THREADS=2 python benchmarks/bench_malloc_tuning.py --workload llm --rounds 2

Each round runs the workload once in a child process per setting (the order alternates between rounds, so a
machine that slows down during the run does not favour one setting), and the summary gives the medians over the
rounds of each child's median step time, CPU time in user and kernel mode, and minor page faults per step.

- `connector`: alignment steps (stage 1 of the recipe, no LLM) of the `small` preset's connector on random BEV
  windows (batch 8, 6 agents x 3 frames x 32 x 64 x 64, float16 cast to float32 per step as the collator does).
- `llm`: connector-training steps on the frozen SmolLM2-135M (bfloat16 where native, eager attention, as the
  recipe's `smollm2.yaml`), random BEV windows and real instructions and answers (`bench_train_step.py`'s items).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

SETTINGS = ("system", "keep_freed")


def run_child(args: argparse.Namespace) -> None:
    from bev_connector.malloc_tuning import keep_freed_memory

    applied = keep_freed_memory()
    import torch

    sys.path.insert(0, str(Path(__file__).parent))
    torch.manual_seed(0)
    if args.workload == "connector":
        step, batch_size = connector_workload(torch, args.batch_size)
    else:
        step, batch_size = llm_workload(torch, args.batch_size)
    times, before = [], None
    for index in range(args.warmup + args.steps):
        if index == args.warmup:
            before = resource.getrusage(resource.RUSAGE_SELF)
        start = time.perf_counter()
        step()
        times.append(time.perf_counter() - start)
    after = resource.getrusage(resource.RUSAGE_SELF)
    timed = times[args.warmup :]
    print(json.dumps({
        "applied": applied,
        "threads": torch.get_num_threads(),
        "batch_size": batch_size,
        "median_step_s": statistics.median(timed),
        "user_s_per_step": (after.ru_utime - before.ru_utime) / args.steps,
        "system_s_per_step": (after.ru_stime - before.ru_stime) / args.steps,
        "minor_faults_per_step": (after.ru_minflt - before.ru_minflt) / args.steps,
        "max_rss_mb": after.ru_maxrss / 1024,
    }))  # fmt: skip


def connector_workload(torch, batch_size: int):
    from bench_train_step import CONNECTOR
    from connector_speed import inputs_for

    from bev_connector.configuration_bev_connector import BevConnectorConfig
    from bev_connector.modeling_bev_connector import BevInjectionConnector
    from bev_connector.training.probe_training import LabelProbe

    # the demo's connector (the recipe's sizes, helpers max-pooled, the link drawn on the grid)
    config = BevConnectorConfig(
        llm_hidden_size=576, bev_channels=32, bev_height=64, bev_width=64, **CONNECTOR
    )
    connector = BevInjectionConnector(config).train()
    probe = LabelProbe(config, num_tasks=3)
    inputs = inputs_for(config, batch_size, torch.device("cpu"), torch.float32)
    stored_bev = inputs.pop("bev").half()
    inputs["rsu_position"] = torch.tensor([10.0, 5.0, 6.0]).expand(batch_size, 3)
    task_index = torch.arange(batch_size) % 3
    labels = (torch.arange(batch_size) % 2).float()
    optimizer = torch.optim.AdamW([*connector.parameters(), *probe.parameters()], lr=1e-4)

    def step() -> None:
        optimizer.zero_grad(set_to_none=True)
        output = connector(bev=stored_bev.float(), **inputs)
        loss = torch.nn.functional.binary_cross_entropy_with_logits(probe(output, task_index), labels)
        loss.backward()
        optimizer.step()

    return step, batch_size


def llm_workload(torch, batch_size: int):
    from bench_train_step import CONNECTOR, synthetic_items

    from bev_connector import attach
    from bev_connector.backbones.loading import load_backbone
    from bev_connector.data.collator import METADATA_KEYS, BevDataCollator

    backbone, tokenizer = load_backbone("smollm2", dtype="bfloat16_if_native", attn_implementation="eager")
    model = attach(backbone, tokenizer=tokenizer, bev_channels=32, bev_height=64, bev_width=64, **CONNECTOR)
    model.train()
    items = synthetic_items(tokenizer, model.config, batch_size, seed=0)
    collator = BevDataCollator(pad_token_id=int(tokenizer.pad_token_id))
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)

    def step() -> None:
        batch = {k: v for k, v in collator(items).items() if k not in METADATA_KEYS}
        optimizer.zero_grad(set_to_none=True)
        model(**batch).loss.backward()
        optimizer.step()

    return step, batch_size


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--workload", choices=("connector", "llm"), default="connector")
    parser.add_argument("--rounds", type=int, default=3, help="child processes per setting")
    parser.add_argument("--steps", type=int, default=8, help="timed steps per child")
    parser.add_argument("--warmup", type=int, default=2, help="untimed steps first")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--child", choices=SETTINGS, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        run_child(args)
        return

    from bev_connector.malloc_tuning import ENVIRONMENT, OPT_OUT_VARIABLE

    base_env = {k: v for k, v in os.environ.items() if k not in ENVIRONMENT and k != OPT_OUT_VARIABLE}
    base_env.setdefault("HF_HUB_OFFLINE", "1")
    results: dict[str, list[dict]] = {setting: [] for setting in SETTINGS}
    for round_index in range(args.rounds):
        order = SETTINGS if round_index % 2 == 0 else SETTINGS[::-1]
        for setting in order:
            env = dict(base_env, **({OPT_OUT_VARIABLE: "system"} if setting == "system" else {}))
            command = [sys.executable, __file__, "--child", setting, "--workload", args.workload,
                       "--steps", str(args.steps), "--warmup", str(args.warmup), "--batch-size", str(args.batch_size)]  # fmt: skip
            done = subprocess.run(command, env=env, capture_output=True, text=True, check=True)
            result = json.loads(done.stdout.strip().splitlines()[-1])
            results[setting].append(result)
            print(f"round {round_index} {setting:10s} step {result['median_step_s']:.3f} s "
                  f"(user {result['user_s_per_step']:.3f}, system {result['system_s_per_step']:.3f}, "
                  f"faults {result['minor_faults_per_step']:.0f}, max RSS {result['max_rss_mb']:.0f} MB)", flush=True)  # fmt: skip
    summary = {
        setting: {
            key: round(statistics.median(r[key] for r in runs), 4) for key in runs[0] if key != "applied"
        }
        for setting, runs in results.items()
    }
    summary["applied"] = [r["applied"] for r in results["keep_freed"]]
    summary["step_time_ratio_system_over_keep_freed"] = round(
        summary["system"]["median_step_s"] / summary["keep_freed"]["median_step_s"], 3
    )
    print(json.dumps({"workload": args.workload, "rounds": args.rounds, **summary}, indent=2))


if __name__ == "__main__":
    main()
