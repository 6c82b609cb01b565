"""`bev-connector simulate`: generate a multimodal V2I dataset with the embedded co-simulator."""

from __future__ import annotations

import argparse
import json

from .config import PRESETS


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default="small", help=f"one of {sorted(PRESETS)} (default: small)")
    parser.add_argument("--out", required=True, help="output folder (created; resumes what it finds there)")
    parser.add_argument("--seed", type=int, default=None, help="master seed (default: the preset's, 0)")
    parser.add_argument("--episodes", type=int, default=None, help="override the number of episodes")
    parser.add_argument("--frames", type=int, default=None, help="override the frames per episode")
    parser.add_argument("--workers", type=int, default=1, help="parallel processes (default 1)")
    parser.add_argument("--shard", default="0/1", help="'i/n': simulate the i-th of n ranges of episodes")
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="replace a finished dataset or discard episodes of another configuration (refused without it)",
    )
    parser.add_argument("--keep-parts", action="store_true", help="keep the per-episode parts after assembly")
    parser.add_argument("--no-assemble", action="store_true", help="only simulate this shard's episodes")
    parser.add_argument("--parquet", action="store_true", help="also export parquet files")
    parser.add_argument(
        "--push-to-hub", default=None, metavar="REPO_ID", help="upload the dataset (needs network)"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument(
        "--shares-only",
        action="store_true",
        help="simulate labels only (traffic, radio, LiDAR; no cameras, nothing written) and print the family "
        "shares, evidence strata and shortcut-rule accuracies (--out is not used)",
    )
    parser.add_argument(
        "--shares-episodes",
        type=int,
        default=None,
        metavar="N",
        help="with --shares-only: simulate every k-th episode so that about N episodes are simulated",
    )


def _print_summary(summary: dict) -> None:
    print(f"episodes: {summary['num_episodes']}, frames: {summary['num_frames_total']}, "
          f"samples: {summary['samples_per_split']}")  # fmt: skip
    if "frames_per_second" in summary:
        print(f"frames/s: {summary['frames_per_second']} (wall {summary['run']['wall_s']} s, "
              f"workers {summary['run']['workers']}); stage seconds: {summary['run']['stage_seconds']}")  # fmt: skip
        print(f"process CPU seconds per stage: {summary['run']['stage_cpu_seconds']}")
    for task, per in summary["label_balance"].items():
        print(f"labels {task}: " + ", ".join(f"{w} {v['neg']}/{v['pos']}" for w, v in per.items()))
    for split, vis in summary["visibility"].items():
        print(f"visibility {split}: {json.dumps(vis)}")
    print(f"max RSU-ego distance {summary['max_rsu_ego_distance_m']} m; frames with the RSU outside the "
          f"±{summary['bev_range_m']} m BEV grid: {summary['frames_rsu_outside_bev_range']}")  # fmt: skip
    print(f"dataset {summary['dataset_size_mb']} MB, {summary['mean_episode_size_mb']} MB per episode")
    if "shares" in summary:
        from .shares import format_shares

        for line in format_shares(summary["shares"]):
            print(line)


def run(args: argparse.Namespace) -> int:
    """Simulate (and assemble) as asked; a user error prints one line and returns 2 (see `bev_connector.cli`)."""
    from ..cli import run_reporting_errors

    return run_reporting_errors(lambda: _run(args), "bev-connector", bool(getattr(args, "debug", False)))


def _run(args: argparse.Namespace) -> int:
    from ..cli import CommandError
    from .config import preset_config
    from .llvm import LLVMUnavailableError
    from .runner import generate, parse_shard

    overrides = {}
    if args.seed is not None:
        overrides["seed"] = args.seed
    if args.episodes is not None:
        overrides["num_episodes"] = args.episodes
    if args.frames is not None:
        overrides["num_frames"] = args.frames
    try:
        config = preset_config(args.preset, **overrides)
        if args.shares_only:
            return _shares_only(config, args)
        result = generate(
            config,
            args.out,
            workers=args.workers,
            shard=parse_shard(args.shard),
            progress=not args.no_progress,
            assemble=not args.no_assemble,
            overwrite=args.overwrite,
            keep_parts=args.keep_parts,
            parquet=args.parquet,
        )
    except LLVMUnavailableError as error:
        # a missing prerequisite, not a bug: one line (bev_connector.cli reports ValueErrors the same way)
        raise CommandError(str(error)) from error
    if result["status"] == "partial":
        print(
            f"simulated episodes {result['episodes_run']}; the dataset is assembled once every episode exists"
        )
        return 0
    print(f"{result['status']}: {args.out}")
    _print_summary(result["summary"])
    if args.push_to_hub:
        from .assemble import push_dataset_to_hub

        push_dataset_to_hub(args.out, args.push_to_hub)
    return 0


def _shares_only(config, args: argparse.Namespace) -> int:
    """`--shares-only`: the shares of the preset (or of every k-th of its episodes) from labels alone."""
    from .llvm import ensure_llvm
    from .shares import format_shares, simulate_shares

    ensure_llvm()
    step = 1
    if args.shares_episodes:
        step = max(1, config.num_episodes // args.shares_episodes)
    episodes = list(range(0, config.num_episodes, step))
    shares = simulate_shares(config, episodes, progress=not args.no_progress)
    print(f"shares of {len(episodes)} of {config.num_episodes} episodes ({shares['frames']} frames, labels only) "
          f"in {shares['wall_s']} s; process CPU seconds per stage: {shares['cpu_s_per_stage']}")  # fmt: skip
    for line in format_shares(shares):
        print(line)
    return 0
