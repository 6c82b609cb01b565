"""Dr.Jit's `OptimizeLoops` flag on and off in the radio solve: CPU time per solve and whether the paths agree.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_radio_optimize_loops.py [--episodes 3] [--frames 16]

Builds the first `--episodes` episodes of the `small` preset in turn in one process (one Dr.Jit thread), moves
their vehicles frame by frame and solves each frame's RSU -> ego link twice with the simulator's `RadioLink`, once
with the flag on and once off, alternating which goes first, so both see the same machine load. The first frame
of every episode (where kernels may be compiled) is left out of the timings. Prints the median CPU time per
solve of each setting, the mean ratio off / on, and whether every frame's power, LoS flag, path count and path
summary are identical.
"""

from __future__ import annotations

import argparse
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
from bev_connector.sim.weather import weather_config  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--episodes", type=int, default=3, help="episodes solved in turn (default: %(default)s)"
    )
    parser.add_argument("--frames", type=int, default=16, help="frames per episode (default: %(default)s)")
    args = parser.parse_args()
    if args.frames < 2 or args.episodes < 1:
        parser.error("--frames must be >= 2 and --episodes >= 1")

    import drjit as dr

    dr.set_thread_count(1)  # as a simulator worker
    config = preset_config("small", num_episodes=args.episodes, num_frames=args.frames)
    cpu_s: dict[bool, list[float]] = {True: [], False: []}
    links: dict[bool, list[tuple]] = {True: [], False: []}
    for episode, weather in enumerate(config.episode_weathers()):
        town = build_town(config.town, config.rng(episode, "town"))
        traffic = simulate_traffic(town, config.traffic, args.frames, config.rng(episode, "traffic"))
        scene = build_episode_scene(town, traffic.boxes[0], traffic.vehicle_ids, config.radio.frequency_hz)
        link = RadioLink(scene.scene, config.radio, town.rsu_position, weather_config(weather).rain_rate_mm_h)
        for t in range(args.frames):
            scene.move_vehicles(traffic.boxes[t])
            for optimize in (False, True) if t % 2 == 0 else (True, False):
                link.optimize_loops = optimize
                start = time.process_time()
                result = link.solve(traffic.ego_antenna[t])
                if t > 0:
                    cpu_s[optimize].append(time.process_time() - start)
                links[optimize].append(
                    (result.rx_power_dbm, result.los, result.num_paths, result.path_summary)
                )
    on, off = np.array(cpu_s[True]), np.array(cpu_s[False])
    print(
        json.dumps(
            {
                "solves_per_setting": len(on),
                "cpu_ms_median_optimize_loops_on": round(1e3 * float(np.median(on)), 1),
                "cpu_ms_median_optimize_loops_off": round(1e3 * float(np.median(off)), 1),
                "mean_ratio_off_over_on": round(float(off.mean() / on.mean()), 3),
                "identical_links": links[True] == links[False],
                "load_average": os.getloadavg(),
            }
        )
    )


if __name__ == "__main__":
    main()
