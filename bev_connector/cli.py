"""`bev-connector` command line: one sub-command per job, each implemented next to the code it drives.

A sub-command module defines `configure(parser: argparse.ArgumentParser) -> None` and
`run(args: argparse.Namespace) -> int`; `args.argv` holds the arguments the command was given (`main(argv)`'s, not
necessarily `sys.argv`), for commands that record how they were started. Modules are imported only when their
command runs, so `--help` stays fast and the simulator's heavy imports are not paid by the other commands.

Errors: a user mistake (a bad value, a missing or damaged file, a folder that holds another artefact) prints one
line, `bev-connector: error: <message>`, and exits 2. Which exceptions count as user mistakes is `USER_ERRORS`:
`ValueError` (bad values, damaged JSON), `OSError` (missing files, permissions, a full disk), `CommandError`
(what a sub-command reports for a missing prerequisite) and a `KeyError` raised with a sentence (a bare dict
lookup's carries just the key and is a bug). Anything else (`TypeError`, `IndexError`, a torch
`RuntimeError`, ...) is a bug and keeps its traceback. `--debug` (before or after the command name) or
`BEV_CONNECTOR_DEBUG=1` shows the traceback of user mistakes too.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Callable, Sequence

from .malloc_tuning import keep_freed_memory
from .redaction import redact_text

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


DEBUG_ENV = "BEV_CONNECTOR_DEBUG"


class CommandError(Exception):
    """A user mistake or missing prerequisite, reported as one line (e.g. no usable LLVM for the simulator)."""


# Exceptions that describe the user's input or environment, not a bug: reported without a traceback.
USER_ERRORS: tuple[type[BaseException], ...] = (ValueError, OSError, CommandError)


def is_user_error(error: BaseException) -> bool:
    """A `USER_ERRORS` instance, or a `KeyError` raised with a sentence (e.g. "agent frame '0/3/1' is not in the
    cache ..."): a bare dict lookup's `KeyError` carries just the key and stays a bug with its traceback."""
    if isinstance(error, USER_ERRORS):
        return True
    return (
        isinstance(error, KeyError)
        and len(error.args) == 1
        and isinstance(error.args[0], str)
        and len(error.args[0].split()) >= 3
    )


def debug_requested(argv: Sequence[str] = ()) -> bool:
    """`--debug` among `argv`, or `BEV_CONNECTOR_DEBUG` set to a true value."""
    return "--debug" in argv or os.environ.get(DEBUG_ENV, "").lower() in ("1", "true", "yes", "on")


def error_message(error: BaseException) -> str:
    """The one-line text of a user error: its message, with the file name an `OSError` carries."""
    if isinstance(error, OSError) and error.strerror and error.filename is not None:
        return f"{error.strerror}: {error.filename}"
    text = error.args[0] if isinstance(error, KeyError) else str(error)  # str(KeyError) adds quotes
    # one line, whatever the message holds; a message may quote an argument, and so a token, back
    return redact_text(" ".join(str(text).split())) or type(error).__name__


def run_reporting_errors(function: Callable[[], int], prog: str, debug: bool = False) -> int:
    """`function()`, with user errors (`USER_ERRORS`) printed as `PROG: error: MESSAGE` and exit status 2.

    With `debug` they propagate with their traceback; other exceptions always do. Ctrl-C exits 130 quietly.
    """
    try:
        return int(function() or 0)
    except (*USER_ERRORS, KeyError) as error:
        if debug or not is_user_error(error):
            raise
        print(f"{prog}: error: {error_message(error)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        if debug:
            raise
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130


def _command_name(argv: Sequence[str]) -> str | None:
    return next((arg for arg in argv if not arg.startswith("-")), None)


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bev-connector",
        description="Collaborative BEV perception for frozen Hugging Face (M)LLMs: V2I link prediction.",
    )
    parser.add_argument("--debug", action="store_true", help=f"show tracebacks of user errors (or {DEBUG_ENV}=1)")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module_name, help_text) in COMMANDS.items():
        sub = subparsers.add_parser(name, help=help_text, description=help_text)
        if name == command:
            module = importlib.import_module(module_name)
            module.configure(sub)
            if not getattr(module, "PASS_THROUGH", False):
                sub.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                                 help="show the traceback of a user error")  # fmt: skip
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run `bev-connector ARGV`; returns the exit status (2 for a user error, see the module docstring)."""
    keep_freed_memory()
    argv = list(sys.argv[1:] if argv is None else argv)
    # the global flag, before the command name (a pass-through command's own flags are left alone)
    leading = []
    while argv and argv[0] == "--debug":
        leading.append(argv.pop(0))
    debug = bool(leading) or debug_requested()
    command = _command_name(argv)
    if command in COMMANDS and argv and argv[0] == command:
        module = importlib.import_module(COMMANDS[command][0])
        # its own parser reads everything after the name, --help too
        if getattr(module, "PASS_THROUGH", False):
            namespace = argparse.Namespace(command=command, recipe_args=argv[1:], argv=argv, debug=debug)
            return run_reporting_errors(lambda: module.run(namespace), "bev-connector", debug)
    parser = build_parser(command if command in COMMANDS else None)
    args = parser.parse_args(leading + argv)
    if args.command is None:
        parser.print_help()
        return 2
    args.argv = argv
    args.debug = bool(args.debug) or debug
    module = importlib.import_module(COMMANDS[args.command][0])
    return run_reporting_errors(lambda: module.run(args), "bev-connector", args.debug)


if __name__ == "__main__":
    sys.exit(main())
