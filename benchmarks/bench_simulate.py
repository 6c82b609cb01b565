"""Frames per second of `bev-connector simulate` and the cost split (radio, LiDAR, cameras, writing).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_simulate.py --preset small --workers 2

Runs the preset into a temporary folder (or `--out`) and prints: wall time, frames/s, seconds per frame of every
stage (summed over the worker processes, so with 2 workers they add up to about twice the wall time), the dataset
size per episode and the run summary. Target on 2 cores: >= 3 frames/s at default fidelity.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--preset", default="small")
    parser.add_argument("--episodes", type=int, default=None)
    parser.add_argument("--frames", type=int, default=None)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", default=None, help="keep the dataset here (default: a temporary folder)")
    parser.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = parser.parse_args()

    from bev_connector.sim.config import preset_config
    from bev_connector.sim.runner import generate

    overrides = {}
    if args.episodes is not None:
        overrides["num_episodes"] = args.episodes
    if args.frames is not None:
        overrides["num_frames"] = args.frames
    config = preset_config(args.preset, **overrides)
    out = args.out or tempfile.mkdtemp(prefix="bench_simulate_")
    start = time.perf_counter()
    result = generate(config, out, workers=args.workers, progress=True, overwrite=True)
    total_wall = time.perf_counter() - start
    run = result["run"]
    summary = result["summary"]
    frames = run["frames_simulated"]
    stage_per_frame = {k: round(v / frames, 4) for k, v in run["stage_seconds"].items()}
    cpu_per_frame = {k: round(v / frames, 4) for k, v in run["stage_cpu_seconds"].items()}
    cpu_total = sum(run["stage_cpu_seconds"].values()) / frames
    figures = {
        "preset": config.preset,
        "episodes": config.num_episodes,
        "frames": frames,
        "workers": args.workers,
        "cpu_count": os.cpu_count(),
        "load_average_at_end": os.getloadavg(),
        "simulate_wall_s": run["wall_s"],
        "total_wall_s_with_assembly": round(total_wall, 2),
        "frames_per_second": round(frames / run["wall_s"], 3),
        "frames_per_second_with_assembly": round(frames / total_wall, 3),
        "stage_seconds_per_frame_summed_over_workers": stage_per_frame,
        # process CPU seconds (all threads) per frame: robust to other load on a shared machine
        "stage_cpu_seconds_per_frame": cpu_per_frame,
        "cpu_seconds_per_frame": round(cpu_total, 4),
        "frames_per_second_if_2_free_cores": round(2.0 / cpu_total, 3),
        "mean_episode_size_mb": summary["mean_episode_size_mb"],
        "dataset_size_mb": summary["dataset_size_mb"],
        "label_balance": summary["label_balance"],
        "visibility": summary["visibility"],
        "max_rsu_ego_distance_m": summary["max_rsu_ego_distance_m"],
    }
    print(json.dumps(figures, indent=2))
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(figures, handle, indent=2)
    if args.out is None:
        shutil.rmtree(out, ignore_errors=True)


if __name__ == "__main__":
    main()
