"""The frozen backbone's forward + backward on the answer span, with and without a contiguous LM-head input.

    OMP_NUM_THREADS=2 python benchmarks/bench_lm_head_input.py                      # SmolLM2, bfloat16 if native
    OMP_NUM_THREADS=2 python benchmarks/bench_lm_head_input.py --dtype float32
    python benchmarks/bench_lm_head_input.py --backbone tiny:llama --steps 2        # quick check

`logits_to_keep` hands the vocabulary projection a slice of the hidden states, a non-contiguous view; on a CPU
a linear layer over such a view copies its weight once per batch row (pytorch/pytorch#151934).
`backbones.make_lm_head_input_contiguous` (registered by `attach`) copies the few kept positions instead. Both
variants run in the same process, alternating, on the same inputs: the LM head alone (forward) and the whole
backbone step as connector training runs it (`inputs_embeds` that require grad, a frozen backbone, the loss on
the last `--keep` positions). Prints medians in seconds and their ratio as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

import torch  # noqa: E402

from bev_connector.backbones.introspection import make_lm_head_input_contiguous  # noqa: E402
from bev_connector.backbones.loading import load_backbone  # noqa: E402


def median_seconds(fn, steps: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(steps):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--backbone", default="smollm2")
    parser.add_argument("--dtype", default="bfloat16_if_native", help="float32, bfloat16 or bfloat16_if_native")
    parser.add_argument("--batch_size", type=int, default=8)
    parser.add_argument("--sequence_length", type=int, default=96, help="the demo's assembled length")
    parser.add_argument("--keep", type=int, default=36, help="positions the LM head runs on (the answer span)")
    parser.add_argument("--steps", type=int, default=5)
    args = parser.parse_args()

    torch.manual_seed(0)
    model, _ = load_backbone(args.backbone, dtype=args.dtype, attn_implementation="eager")
    model.requires_grad_(False)
    dtype = model.get_input_embeddings().weight.dtype
    hidden = model.get_input_embeddings().embedding_dim
    embeds = (torch.randn(args.batch_size, args.sequence_length, hidden) * 0.02).to(dtype).requires_grad_()
    mask = torch.ones(args.batch_size, args.sequence_length, dtype=torch.long)
    head = model.get_output_embeddings()
    states = torch.randn(args.batch_size, args.sequence_length, hidden, dtype=dtype)

    def head_forward() -> None:
        with torch.no_grad():
            head(states[:, -args.keep :])

    def backbone_step() -> None:
        logits = model(inputs_embeds=embeds, attention_mask=mask, logits_to_keep=args.keep).logits
        logits.float().logsumexp(-1).mean().backward()
        embeds.grad = None

    timings: dict[str, dict[str, list[float]]] = {"lm_head_forward": {}, "backbone_step": {}}
    for _ in range(2):  # alternate the variants so that drift in the machine's speed hits both
        for variant in ("strided", "contiguous"):
            hook = make_lm_head_input_contiguous(model) if variant == "contiguous" else None
            for name, fn in (("lm_head_forward", head_forward), ("backbone_step", backbone_step)):
                timings[name].setdefault(variant, []).append(median_seconds(fn, args.steps))
            if hook is not None:
                hook.remove()
    summary = {
        "backbone": args.backbone,
        "dtype": str(dtype),
        "threads": torch.get_num_threads(),
        "batch_size": args.batch_size,
        "sequence_length": args.sequence_length,
        "keep": args.keep,
    }
    for name, by_variant in timings.items():
        strided, contiguous = (min(by_variant[v]) for v in ("strided", "contiguous"))
        summary[name] = {
            "strided_s": round(strided, 4),
            "contiguous_s": round(contiguous, 4),
            "speed_up": round(strided / contiguous, 2),
        }
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
