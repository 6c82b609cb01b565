"""`make demo`: the helper-only story on a slice of the benchmark's scene mix, on a laptop CPU.

Simulates the `demo` experiment preset (30 episodes of the `benchmark` simulator preset's four scene families:
shadowed lane, hidden crossing, beyond the ego's range, ego-visible control), pre-trains and freezes the BEV
encoder, caches its features, trains the BEV-injection connector on the frozen SmolLM2-135M-Instruct and the
ego-only and collaborative LSTM heads, evaluates them on the held-out test episodes beside the shortcut rules,
the oracles and the same connector with every helper masked, and prints each system's balanced accuracy where
the ego saw the deciding object and where only a helper did. Every stage caches its output under `--out`, so an
interrupted demo resumes.

    python examples/demo.py [--out outputs/demo] [--systems ...]

Ten test episodes are too few to separate systems; the `benchmark` preset (84 test episodes) does that:
`bev-connector experiments --preset benchmark --out DIR`. The ego-only LLM (Img+LiDAR) joins the demo's table
with `bev-connector experiments --preset demo --out outputs/demo --systems ego_llm_img_lidar` (it resumes into
the demo's folder and trains only the missing system).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from bev_connector.cli import main as cli_main
from bev_connector.experiments.report import format_headline_table, format_paired

# the story: the connector with its helpers against itself without them, an ego-only and a collaborative head
DEMO_SYSTEMS = "bev_injection,lstm,collaborative_lstm"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--out", default="outputs/demo", help="output folder; a rerun resumes (default: %(default)s)"
    )
    parser.add_argument("--systems", default=DEMO_SYSTEMS, help="systems to run (default: %(default)s)")
    parser.add_argument(
        "--preset", default="demo", help="experiment preset (default: %(default)s; `smoke` checks the path in a minute)"
    )
    args = parser.parse_args(argv)

    start = time.perf_counter()
    status = cli_main(["experiments", "--preset", args.preset, "--out", args.out, "--systems", args.systems])
    if status:
        return status
    results = json.loads((Path(args.out) / "results.json").read_text())
    print("\n## What the helpers add: balanced accuracy per evidence stratum, test split [95% CI]\n")
    print(format_headline_table(results) or "(the dataset holds no evidence strata)")
    paired = format_paired(results, strata=("helper_only",))
    if paired is not None:
        print("\n## Paired differences on the helper-only questions (accuracy points, 95% CI)\n")
        print(paired)
    print(f"\nThe full report: {args.out}/report.md")
    print(f"demo finished in {(time.perf_counter() - start) / 60:.1f} min; results in {args.out}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
