"""Train a BEV-injection connector on a frozen (M)LLM: only the connector's parameters are trained.

    python recipes/train.py --config recipes/configs/smollm2.yaml --dataset_dir data/small
    accelerate launch --config_file recipes/accelerate/multi_gpu_ddp.yaml recipes/train.py \\
        --config recipes/configs/llama32-11b-vision.yaml --dataset_dir data/paper

Every field of the YAML file can be overridden by a flag of the same name (e.g. `--output_dir`, `--max_steps`);
`python recipes/train.py --help` lists them all. See `bev_connector.training.recipe` for the steps.
`--overwrite` replaces a finished connector of another configuration in `--output_dir` (refused without it);
a user error prints `train.py: error: MESSAGE` and exits 2, and a bare `--debug` shows its traceback.
"""

from __future__ import annotations

import os
import sys

# Torch at 2 threads was at times 10-30x slower than at 1 on small CPUs; respect an explicit setting.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

from bev_connector.training.recipe import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
