"""BEV IoU per class, overall and per weather, of the pre-trained encoder's class maps."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


class BevIoU:
    """Accumulates per-class intersection and union over BEV maps, grouped (e.g. by weather).

    Args:
        class_names: `K` class names, index = class id.
    """

    def __init__(self, class_names: Sequence[str]) -> None:
        self.class_names = list(class_names)
        self.intersection: dict[str, np.ndarray] = {}
        self.union: dict[str, np.ndarray] = {}
        self.target_cells: dict[str, np.ndarray] = {}

    def update(self, prediction: np.ndarray, target: np.ndarray, groups: Sequence[str] | None = None) -> None:
        """Add a batch.

        Args:
            prediction: `[B, H, W]` predicted class ids.
            target: `[B, H, W]` true class ids.
            groups: `[B]` group name of each map (e.g. its weather); all maps also count in `"all"`.
        """
        prediction, target = np.asarray(prediction), np.asarray(target)
        if prediction.shape != target.shape or prediction.ndim != 3:
            raise ValueError(
                f"prediction and target must both be [B, H, W], got {prediction.shape} and {target.shape}"
            )
        groups = list(groups) if groups is not None else ["all"] * len(target)
        if len(groups) != len(target):
            raise ValueError(f"groups has {len(groups)} entries for a batch of {len(target)} maps")
        k = len(self.class_names)
        for b, group in enumerate(groups):
            for name in {"all", group}:
                inter = self.intersection.setdefault(name, np.zeros(k, np.int64))
                union = self.union.setdefault(name, np.zeros(k, np.int64))
                cells = self.target_cells.setdefault(name, np.zeros(k, np.int64))
                for c in range(k):
                    p, t = prediction[b] == c, target[b] == c
                    inter[c] += np.count_nonzero(p & t)
                    union[c] += np.count_nonzero(p | t)
                    cells[c] += np.count_nonzero(t)

    def compute(self) -> dict[str, dict[str, float]]:
        """`{group: {class: IoU, ..., "mean_foreground": mean over non-background classes present}}`.

        A class with an empty union in a group (never predicted, never present) is left out of that group.
        """
        out: dict[str, dict[str, float]] = {}
        for group in sorted(self.intersection, key=lambda g: (g != "all", g)):
            inter, union = self.intersection[group], self.union[group]
            scores = {
                name: float(inter[c] / union[c]) for c, name in enumerate(self.class_names) if union[c] > 0
            }
            foreground = [
                scores[n] for c, n in enumerate(self.class_names) if c > 0 and self.target_cells[group][c] > 0
            ]
            if foreground:
                scores["mean_foreground"] = float(np.mean(foreground))
            out[group] = scores
        return out
