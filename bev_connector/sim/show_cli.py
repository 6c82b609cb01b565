"""`bev-connector show DATASET_DIR --episode E --frames 10 20 --out PNG`: draw chosen frames to a PNG."""

from __future__ import annotations

import argparse
import sys


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "dataset_dir", metavar="DATASET_DIR", help="output folder of `bev-connector simulate`"
    )
    parser.add_argument("--episode", type=int, default=0, help="episode id (default 0)")
    parser.add_argument(
        "--frames", type=int, nargs="+", default=[0], help="frame indices to draw, one row each"
    )
    parser.add_argument("--out", required=True, help="PNG file to write")
    parser.add_argument(
        "--helper", type=int, default=None, help="also show the cameras of this helper (1..5)"
    )
    parser.add_argument("--range", type=float, default=None, dest="range_m",
                        help="half-width of the BEV map around the ego in metres (default: fit RSU and ego)")  # fmt: skip
    parser.add_argument("--dpi", type=int, default=110)


def run(args: argparse.Namespace) -> int:
    from .show import render_show

    if not str(args.out).lower().endswith(".png"):
        print(f"error: --out must name a .png file, got {args.out!r}", file=sys.stderr)
        return 2
    try:
        out = render_show(args.dataset_dir, args.episode, list(args.frames), args.out, args.helper, args.range_m,
                          args.dpi)  # fmt: skip
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except OSError as error:
        print(f"error: cannot write {args.out!r}: {error}", file=sys.stderr)
        return 2
    print(out)
    return 0
