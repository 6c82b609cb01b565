"""Pre-train the BEVFusion-style BEV encoder on a simulated dataset, report BEV IoU, freeze and save it.

    python recipes/pretrain_encoder.py --config recipes/configs/encoder_small.yaml --dataset_dir data/small \\
        --output_dir runs/encoder_small
    bev-connector encode data/small --encoder runs/encoder_small

Every field of the YAML file can be overridden by a flag of the same name (`--num_train_epochs 1`,
`--modality lidar`, ...). See `bev_connector.encoder.pretrain_recipe`. `--overwrite` replaces a finished encoder
of another configuration in `--output_dir`; a user error prints one line and exits 2 (`--debug`: the traceback).
"""

from __future__ import annotations

import os
import sys

# Torch at 2 threads was at times 10-30x slower than at 1 on small CPUs; respect an explicit setting.
os.environ.setdefault("OMP_NUM_THREADS", "1")

from bev_connector.encoder.pretrain_recipe import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
