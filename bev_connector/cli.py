"""`bev-connector` command line: one sub-command per job, each implemented next to the code it drives.

A sub-command module defines `configure(parser: argparse.ArgumentParser) -> None` and
`run(args: argparse.Namespace) -> int`; `args.argv` holds the arguments the command was given (`main(argv)`'s, not
necessarily `sys.argv`), for commands that record how they were started. Modules are imported only when their
command runs, so `--help` stays fast and the simulator's heavy imports are not paid by the other commands.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from .malloc_tuning import keep_freed_memory

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "simulate": ("bev_connector.sim.cli", "generate a multimodal V2I dataset with the embedded co-simulator"),
    "show": (
        "bev_connector.sim.show_cli",
        "draw BEV map, camera views and received power of chosen frames to a PNG",
    ),
    "encode": (
        "bev_connector.encoder.cli",
        "run the frozen BEV encoder over a dataset and cache its features",
    ),
    "train": (
        "bev_connector.training.cli",
        "train a connector on a frozen backbone (the recipe of recipes/train.py)",
    ),
    "experiments": ("bev_connector.experiments.cli", "reproduce the paper's tables and figures on a preset"),
    "ask": ("bev_connector.eval.ask_cli", "answer one instruction for one sample with a trained connector"),
}


def _command_name(argv: Sequence[str]) -> str | None:
    return next((arg for arg in argv if not arg.startswith("-")), None)


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bev-connector",
        description="Collaborative BEV perception for frozen Hugging Face (M)LLMs: V2I link prediction.",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module_name, help_text) in COMMANDS.items():
        sub = subparsers.add_parser(name, help=help_text, description=help_text)
        if name == command:
            importlib.import_module(module_name).configure(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    keep_freed_memory()
    argv = list(sys.argv[1:] if argv is None else argv)
    command = _command_name(argv)
    if command in COMMANDS and argv and argv[0] == command:
        module = importlib.import_module(COMMANDS[command][0])
        # its own parser reads everything after the name, --help too
        if getattr(module, "PASS_THROUGH", False):
            return int(module.run(argparse.Namespace(command=command, recipe_args=argv[1:], argv=argv)) or 0)
    parser = build_parser(command if command in COMMANDS else None)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    args.argv = argv
    return int(importlib.import_module(COMMANDS[args.command][0]).run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
