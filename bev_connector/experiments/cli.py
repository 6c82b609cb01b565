"""`bev-connector experiments`: reproduce the paper's tables and figures at one preset (resumable)."""

from __future__ import annotations

import argparse
from typing import Any

import yaml

from ..redaction import command_line


def configure(parser: argparse.ArgumentParser) -> None:
    from .plan import FEATURES, FIG3_MODES, PRESETS

    parser.add_argument("--preset", choices=sorted(PRESETS), default="small", help="scale of the experiments")
    parser.add_argument("--out", required=True, help="output folder; a rerun into the same folder resumes")
    parser.add_argument(
        "--dataset", default=None, help="reuse this simulated dataset instead of simulating one"
    )
    parser.add_argument(
        "--backbone", default=None, help="frozen LLM (e.g. smollm2, tiny:llama, a Hub id or folder)"
    )
    parser.add_argument("--fig3-mode", choices=FIG3_MODES, default=None, help="how Fig. 3 varies the helpers")
    parser.add_argument(
        "--seed", type=int, default=None, help="seed of the connectors' training, the heads and the bootstrap"
    )
    parser.add_argument(
        "--encoder-seed",
        type=int,
        default=None,
        help="seed of the frozen BEV encoders' pre-training (default 0); seed s > 0 writes its own feature "
        "caches, DATASET/bev_cache/<modality>-encoder-seed<s>",
    )
    parser.add_argument(
        "--features",
        choices=FEATURES,
        default=None,
        help="what the systems read: 'encoder' (default, the frozen encoders' features) or "
        "'visible_ground_truth' (a perception oracle: each agent's true boxes of the objects its own LiDAR hit; "
        "no encoder is trained, only the camera+lidar systems run) or 'visible_ground_truth_true_poses' (the "
        "same, the helpers warped with their true poses); use a new --out",
    )
    parser.add_argument(
        "--helper-counts",
        default=None,
        help="Fig. 3's helper counts, comma-separated (default: the preset's, e.g. 0..5 for small)",
    )
    parser.add_argument(
        "--systems",
        default=None,
        help="comma-separated subset of systems to run (e.g. bev_injection,ego_llm_img_lidar,gru); a later run "
        "without it resumes and adds the rest",
    )
    parser.add_argument(
        "--training",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="a recipes/train.py field for every connector run, on top of the preset's (repeatable; the value "
        "is read as YAML), e.g. --training alignment_steps=400 or --training readout_from_answers=false; "
        "a rerun into a folder whose connectors were trained otherwise stops and names both: use a new --out",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bars or stage messages")


# Recipe fields the runner sets itself for each run.
RUNNER_OWNED_FIELDS = ("config", "output_dir", "dataset_dir", "cache_name", "backbone", "seed", "test_split")


def training_overrides(items: list[str]) -> dict[str, Any]:
    """`["alignment_steps=400", ...]` -> `{"alignment_steps": 400}`; unknown or runner-owned fields are errors."""
    from ..training.arguments import check_known_fields

    overrides: dict[str, Any] = {}
    for item in items:
        field, separator, value = item.partition("=")
        field = field.strip()
        if not separator or not field:
            raise ValueError(f"--training expects FIELD=VALUE (e.g. alignment_steps=400), got {item!r}")
        if field in RUNNER_OWNED_FIELDS:
            raise ValueError(f"--training {field}: the experiment runner sets {field} itself")
        overrides[field] = yaml.safe_load(value)
    check_known_fields(overrides, "--training")
    return overrides


def preset_from_args(args: argparse.Namespace) -> Any:
    """The preset named by `--preset`, with the command line's changes."""
    from .plan import get_preset

    preset = get_preset(args.preset)
    changes: dict[str, Any] = {}
    if args.backbone is not None:
        changes["backbone"] = args.backbone
    if args.fig3_mode is not None:
        changes["fig3_mode"] = args.fig3_mode
    if args.seed is not None:
        changes["seed"] = args.seed
    if args.encoder_seed is not None:
        changes["encoder_seed"] = args.encoder_seed
    if args.features is not None:
        changes["features"] = args.features
        if args.features != "encoder":
            changes["modalities"] = ("camera+lidar",)
    if args.helper_counts is not None:
        changes["helper_counts"] = tuple(int(k) for k in args.helper_counts.split(","))
    if args.training:
        overrides = training_overrides(args.training)
        # a connector field the preset sets (e.g. readout_from_answers) is replaced where the preset keeps it, or
        # the preset's value, merged after the training fields, would win; a run's own fields still win
        own = {key: value for key, value in overrides.items() if key in preset.connector}
        changes["training"] = {**preset.training, **{k: v for k, v in overrides.items() if k not in own}}
        if own:
            changes["connector"] = {**preset.connector, **own}
    return preset.replace(**changes) if changes else preset


def run(args: argparse.Namespace) -> int:
    from .runner import run_experiments, summary_line

    preset = preset_from_args(args)
    # the arguments `bev_connector.cli.main` was given: `examples/demo.py` calls it with its own
    argv = getattr(args, "argv", None)
    command = command_line("bev-connector", argv) if argv else None
    systems = [name.strip() for name in args.systems.split(",") if name.strip()] if args.systems else None
    results = run_experiments(
        preset, args.out, args.dataset, progress=not args.no_progress, command=command, systems=systems
    )
    print(summary_line(results))
    print(f"report: {args.out}/report.md")
    return 0
