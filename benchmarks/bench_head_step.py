"""One training step of each non-LLM head (forward, backward, AdamW) in float32 against bfloat16 autocast.

    OMP_NUM_THREADS=2 python benchmarks/bench_head_step.py [--batch 32] [--channels 34] [--repeats 5]

Inputs are random windows of the `small` experiment's size: 3 frames of 34 x 64 x 64 (the encoder's 32 BEV
channels plus the two link-geometry channels the heads read). Both dtypes run in the same process on the same
inputs, alternating, from the same initial weights; the step time is the median of `--repeats` rounds after a
warm-up. bfloat16 only pays where the CPU multiplies it in hardware (`has_native_bfloat16`, printed), which is
why the presets ask for `compute_dtype: bfloat16_if_native`. Prints one JSON line per head kind.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch
from torch.nn import functional as F

from bev_connector.backbones.loading import has_native_bfloat16
from bev_connector.eval.baselines import SEQUENCE_HEAD_KINDS, SequenceHead, SequenceHeadConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch", type=int, default=32, help="windows per step (default: %(default)s)")
    parser.add_argument("--channels", type=int, default=34, help="channels per map (default: %(default)s)")
    parser.add_argument("--size", type=int, default=64, help="cells per side of a map (default: %(default)s)")
    parser.add_argument("--frames", type=int, default=3, help="frames per window (default: %(default)s)")
    parser.add_argument("--repeats", type=int, default=5, help="timed rounds (default: %(default)s)")
    args = parser.parse_args()

    generator = torch.Generator().manual_seed(0)
    bev = torch.randn(args.batch, args.frames, args.channels, args.size, args.size, generator=generator).half()
    labels = torch.randint(0, 2, (args.batch,), generator=generator)
    print(json.dumps({"threads": torch.get_num_threads(), "native_bfloat16": has_native_bfloat16()}))
    for kind in SEQUENCE_HEAD_KINDS:
        steps = {}
        for dtype in ("float32", "bfloat16"):
            torch.manual_seed(0)
            head = SequenceHead(SequenceHeadConfig(kind, args.channels, args.frames, compute_dtype=dtype)).train()
            optimizer = torch.optim.AdamW(head.parameters(), lr=1e-3)

            def step(head=head, optimizer=optimizer) -> None:
                loss = F.cross_entropy(head(bev), labels)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()

            step()  # warm-up
            steps[dtype] = step
        times: dict[str, list[float]] = {dtype: [] for dtype in steps}
        for _ in range(args.repeats):
            for dtype, step in steps.items():
                start = time.perf_counter()
                step()
                times[dtype].append(time.perf_counter() - start)
        medians = {dtype: statistics.median(values) for dtype, values in times.items()}
        print(
            json.dumps(
                {
                    "kind": kind,
                    "float32_s": round(medians["float32"], 4),
                    "bfloat16_s": round(medians["bfloat16"], 4),
                    "speedup": round(medians["float32"] / medians["bfloat16"], 2),
                }
            )
        )


if __name__ == "__main__":
    main()
