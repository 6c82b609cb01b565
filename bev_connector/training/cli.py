"""`bev-connector train`: the connector-training recipe of `recipes/train.py`, as a sub-command.

Every argument after `train` goes to the recipe unchanged, so the two commands take the same flags:

    bev-connector train --config smollm2 --dataset_dir data/small --output_dir outputs/connector
    bev-connector train --help          # every field of the recipe's YAML, as a flag

`--config` takes a YAML file or the name of a packaged recipe config (`tiny`, `smollm2`, `llama32-11b-vision`).
`--overwrite` replaces a finished connector of another configuration in `--output_dir` (refused without it).
"""

from __future__ import annotations

import argparse

PROG = "bev-connector train"
PASS_THROUGH = True  # bev_connector.cli hands over the arguments unparsed: the recipe's parser owns them


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "recipe_args", nargs=argparse.REMAINDER, help="recipe flags: --config FILE|NAME and any field of it"
    )


def run(args: argparse.Namespace) -> int:
    from .recipe import main

    return main(list(args.recipe_args), prog=PROG, debug=bool(getattr(args, "debug", False)))
