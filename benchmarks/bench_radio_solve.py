"""Where a Sionna RT solve's time goes: Dr.Jit kernel execution and code generation against the rest (tracing).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_radio_solve.py [--frames 12] [--samples 30000]
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_radio_solve.py --episodes 20 --frames 40   # the demo's

Builds the first `--episodes` episodes of the `small` preset (each with its weather's rain rate) in turn in one
process, as a simulator worker does, moves their vehicles frame by frame and solves the RSU -> ego link with the
simulator's `RadioLink`, recording Dr.Jit's kernel history. Per solve it prints the wall time, the kernels
launched, how many missed the kernel cache, and the summed code generation (`codegen`, building and hashing the
kernels' IR), backend compilation and execution times. What the wall time holds beyond those is Python-side
tracing of Sionna's symbolic loops, which a fixed scene size costs whatever the number of rays. The first solve of
every episode (where a new scene's kernels may be compiled) is left out of the medians and summarised apart.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

import bev_connector.sim  # noqa: E402, F401  (finds libLLVM before Dr.Jit loads)
from bev_connector.sim.config import preset_config  # noqa: E402
from bev_connector.sim.radio import RadioLink  # noqa: E402
from bev_connector.sim.scene import build_episode_scene  # noqa: E402
from bev_connector.sim.town import build_town  # noqa: E402
from bev_connector.sim.traffic import simulate_traffic  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--frames", type=int, default=12, help="solves to time (default: %(default)s)")
    parser.add_argument("--samples", type=int, default=None, help="rays per solve (default: the preset's)")
    parser.add_argument(
        "--episodes", type=int, default=1, help="episodes solved in turn (default: %(default)s)"
    )
    args = parser.parse_args()
    if args.frames < 1 or args.episodes < 1:
        parser.error("--frames and --episodes must be >= 1")

    import drjit as dr

    from bev_connector.sim.weather import weather_config

    config = preset_config("small", num_episodes=args.episodes, num_frames=args.frames)
    radio = (
        config.radio
        if args.samples is None
        else dataclasses.replace(config.radio, samples_per_src=args.samples)
    )
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    rows = []
    for episode, weather in enumerate(config.episode_weathers()):
        town = build_town(config.town, config.rng(episode, "town"))
        traffic = simulate_traffic(town, config.traffic, args.frames, config.rng(episode, "traffic"))
        scene = build_episode_scene(town, traffic.boxes[0], traffic.vehicle_ids, radio.frequency_hz)
        rain = weather_config(weather).rain_rate_mm_h
        link = RadioLink(scene.scene, radio, town.rsu_position, rain)
        for t in range(args.frames):
            scene.move_vehicles(traffic.boxes[t])
            dr.kernel_history()  # drops what the move launched
            start = time.perf_counter()
            result = link.solve(traffic.ego_antenna[t])
            wall_ms = (time.perf_counter() - start) * 1e3
            kernels = [k for k in dr.kernel_history() if k.get("type") == dr.KernelType.JIT]
            row = {
                "episode": episode,
                "frame": t,
                "shapes": len(scene.mi_scene.shapes()),
                "wall_ms": round(wall_ms, 1),
                "kernels": len(kernels),
                "cache_misses": sum(1 for k in kernels if not k.get("cache_hit", False)),
                "codegen_ms": round(sum(k.get("codegen_time", 0.0) for k in kernels), 1),
                "backend_ms": round(sum(k.get("backend_time", 0.0) for k in kernels), 1),
                "execution_ms": round(sum(k.get("execution_time", 0.0) for k in kernels), 1),
                "paths": result.num_paths,
            }
            rows.append(row)
            print(json.dumps(row), flush=True)

    first = [r for r in rows if r["frame"] == 0]
    warm = [r for r in rows if r["frame"] > 0] or rows
    median = {
        key: float(np.median([r[key] for r in warm])) for key in ("wall_ms", "codegen_ms", "execution_ms")
    }
    median["rest_ms"] = median["wall_ms"] - median["codegen_ms"] - median["execution_ms"]
    summary = {
        "samples_per_src": radio.samples_per_src,
        "solves": len(warm),
        "median": {k: round(v, 1) for k, v in median.items()},
        "rest_share": round(median["rest_ms"] / median["wall_ms"], 2),
        "mean_wall_ms_all_solves": round(float(np.mean([r["wall_ms"] for r in rows])), 1),
        "first_solves": {
            "wall_ms": [r["wall_ms"] for r in first],
            "cache_misses": [r["cache_misses"] for r in first],
            "backend_ms": [r["backend_ms"] for r in first],
        },
        "load_average": os.getloadavg(),
    }
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
