"""`make demo`: the whole story on the embedded default, on a laptop CPU.

Simulates the `small` preset with the embedded co-simulator, pre-trains and freezes the BEV encoder, caches its
features, trains the BEV-injection connector and the ego-only (Img+LiDAR) baseline on the frozen
SmolLM2-135M-Instruct, evaluates both on the held-out test episodes (Fig. 3's helper sweep included) and prints
the comparison table. Every stage caches its output under `--out`, so an interrupted demo resumes.

    python examples/demo.py [--out outputs/demo] [--systems ...]

The non-LLM heads (about 4.5 min more on two cores) are
`--systems bev_injection,ego_llm_img_lidar,lstm,gru,transformer`, or a later
`bev-connector experiments --preset small --out outputs/demo --systems lstm,gru,transformer`. The full set of
experiments (every ablation, the helper sweep and the weather shift) is
`bev-connector experiments --preset small --out DIR`; a rerun into the demo's folder adds the missing systems.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from bev_connector.cli import main as cli_main

# the comparison the demo tells: BEV injection against the ego-only LLM on the same frozen backbone
DEMO_SYSTEMS = "bev_injection,ego_llm_img_lidar"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--out", default="outputs/demo", help="output folder; a rerun resumes (default: %(default)s)"
    )
    parser.add_argument("--systems", default=DEMO_SYSTEMS, help="systems to run (default: %(default)s)")
    args = parser.parse_args(argv)

    start = time.perf_counter()
    status = cli_main(["experiments", "--preset", "small", "--out", args.out, "--systems", args.systems])
    if status:
        return status
    report = Path(args.out) / "report.md"
    if report.exists():
        print(report.read_text())
    print(f"demo finished in {(time.perf_counter() - start) / 60:.1f} min; results in {args.out}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
