"""Per-query latency of `predict` and the throughput of candidate scoring on the embedded SmolLM2-135M.

    OMP_NUM_THREADS=1 python benchmarks/bench_eval_latency.py [--queries 5] [--samples 32]

The connector has the `recipes/configs/smollm2.yaml` sizes on a 32-channel 64 x 64 BEV map, 6 agents, 3 frames
(randomly initialised: latency does not depend on the weights). BEV windows are random tensors of the cached
shape, so the figures are the connector + frozen LLM cost of a query, not encoding. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--queries", type=int, default=5, help="predict() calls (the first one warms up)")
    parser.add_argument("--samples", type=int, default=32, help="samples scored by candidate likelihood")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--max-new-tokens", type=int, default=16)
    args = parser.parse_args()

    import torch

    from bev_connector.backbones.loading import load_backbone
    from bev_connector.eval.predict import predict
    from bev_connector.eval.scoring import decode_by_likelihood
    from bev_connector.injection import attach
    from bev_connector.prompting import encode_examples
    from bev_connector.tasks import instruction_for

    torch.manual_seed(0)
    start = time.perf_counter()
    backbone, tokenizer = load_backbone("smollm2")
    load_s = time.perf_counter() - start
    model = attach(
        backbone, tokenizer=tokenizer, bev_channels=32, num_frames=3, num_query_tokens=8, ego_token_grid=2,
        qformer_hidden_size=128, qformer_num_hidden_layers=2, qformer_num_attention_heads=4,
        qformer_intermediate_size=256,
    ).eval()  # fmt: skip
    model.tokenizer = tokenizer
    system = "You predict the RSU-to-vehicle radio link from bird's-eye-view features."

    def window() -> dict:
        return {
            "bev": torch.randn(6, 3, 32, 64, 64).half(),
            "poses": torch.zeros(6, 3, 6),
            "agent_mask": torch.ones(6, dtype=torch.bool),
        }

    tasks = ("los", "availability", "blockage")
    latencies = []
    for index in range(args.queries):
        task = tasks[index % 3]
        sample = {**window(), "task": task, "instruction": instruction_for(task, index)}
        latencies.append(
            predict(model, sample, max_new_tokens=args.max_new_tokens, system_prompt=system).latency_s
        )

    items = []
    for index in range(args.samples):
        task = tasks[index % 3]
        text = instruction_for(task, index)
        encoding = encode_examples(
            tokenizer, [text], num_injected_tokens=model.config.num_injected_tokens, system=system
        )
        ids = encoding["input_ids"][0]
        items.append({**window(), "sample_id": str(index), "task": task, "input_ids": ids,
                      "prompt_length": len(ids), "instruction_input_ids": torch.tensor(tokenizer(text)["input_ids"])})  # fmt: skip
    start = time.perf_counter()
    decode_by_likelihood(model, tokenizer, items, batch_size=args.batch_size, progress=False)
    scoring_s = time.perf_counter() - start
    print(
        json.dumps(
            {
                "backbone": "smollm2 (SmolLM2-135M-Instruct, fp32)",
                "connector_parameters": sum(p.numel() for p in model.connector.parameters()),
                "backbone_load_s": round(load_s, 2),
                "predict_latency_s": [round(x, 3) for x in latencies],
                "predict_latency_median_s_after_warmup": round(
                    statistics.median(latencies[1:] or latencies), 3
                ),
                "max_new_tokens": args.max_new_tokens,
                "likelihood_scoring_samples_per_s": round(args.samples / scoring_s, 2),
                "scoring_batch_size": args.batch_size,
                "threads": torch.get_num_threads(),
                "load_average": os.getloadavg(),
                "cpu_count": os.cpu_count(),
                "platform": platform.platform(),
            },
            indent=2,
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
