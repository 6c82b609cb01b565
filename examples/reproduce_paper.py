"""Reproduce the paper's experiments (Table I, Table II, Fig. 3, Fig. 4) at one preset.

    python examples/reproduce_paper.py --preset small --out outputs/small
    python examples/reproduce_paper.py --preset paper --out outputs/paper --backbone meta-llama/Llama-3.2-11B-Vision

The same as `bev-connector experiments ...`: simulate, pre-train and cache the frozen encoders, train every
connector with the training recipe, train the non-LLM heads, evaluate on the held-out test episodes and write
`OUT/report.md`, `OUT/results.json` and the plots. Rerunning into the same folder resumes.
"""

from __future__ import annotations

import argparse
import os
import sys

os.environ.setdefault("OMP_NUM_THREADS", "1")  # torch at 2 threads was often far slower on small CPUs
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")


def main(argv: list[str] | None = None) -> int:
    from bev_connector.eval import cli
    from bev_connector.malloc_tuning import keep_freed_memory

    keep_freed_memory()
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    cli.configure(parser)
    args = parser.parse_args(argv)
    return cli.run(args)


if __name__ == "__main__":
    sys.exit(main())
