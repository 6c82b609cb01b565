"""Load time of the embedded SmolLM2: from its GGUF file against from its dense copy, alternating in one process.

    python benchmarks/bench_backbone_load.py [--repeats 2] [--dtype bfloat16_if_native]

The dense copy is written first into a temporary folder (that one-off cost is reported apart). Each repeat then
loads the backbone once with copies off (`BEV_CONNECTOR_CACHE=off`: the GGUF route) and once from the copy, and
checks that both give the same weights. Prints a JSON report with the medians and their ratio.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import torch  # noqa: E402
from transformers.utils import logging as hf_logging  # noqa: E402

from bev_connector.backbones.dense_cache import CACHE_VARIABLE  # noqa: E402
from bev_connector.backbones.loading import load_backbone  # noqa: E402


def timed_load(dtype: str, cache: str) -> tuple[float, torch.nn.Module]:
    os.environ[CACHE_VARIABLE] = cache
    start = time.perf_counter()
    model, _ = load_backbone("smollm2", dtype=dtype)
    return time.perf_counter() - start, model


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--repeats", type=int, default=2, help="loads per route (default: %(default)s)")
    parser.add_argument("--dtype", default="bfloat16_if_native", help="backbone dtype (default: %(default)s)")
    args = parser.parse_args()
    if args.repeats < 1:
        parser.error(f"--repeats must be >= 1, got {args.repeats}")
    hf_logging.disable_progress_bar()
    torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))
    with tempfile.TemporaryDirectory() as root:
        first, _ = timed_load(args.dtype, root)  # converts the GGUF file and writes the copy
        times: dict[str, list[float]] = {"gguf": [], "dense_copy": []}
        identical = True
        for _ in range(args.repeats):
            seconds, from_gguf = timed_load(args.dtype, "off")
            times["gguf"].append(seconds)
            seconds, from_copy = timed_load(args.dtype, root)
            times["dense_copy"].append(seconds)
            identical &= all(
                torch.equal(a, b)
                for a, b in zip(from_gguf.state_dict().values(), from_copy.state_dict().values(), strict=True)
            )
    medians = {route: statistics.median(values) for route, values in times.items()}
    report = {
        "machine": platform.processor() or platform.machine(),
        "threads": torch.get_num_threads(),
        "dtype": args.dtype,
        "first_load_writing_the_copy_s": round(first, 2),
        "seconds": {route: [round(v, 2) for v in values] for route, values in times.items()},
        "median_s": {route: round(v, 2) for route, v in medians.items()},
        "gguf_over_dense_copy": round(medians["gguf"] / medians["dense_copy"], 1),
        "identical_weights": identical,
    }
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
