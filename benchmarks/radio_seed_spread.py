"""How much the ray tracer's own sampling moves the link: the same frames solved with several solver seeds.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/radio_seed_spread.py [--episode 0] [--frames 40] [--seeds 42 43 44]

Sionna RT's shoot-and-bounce samples one interaction (reflection, refraction or diffraction) per ray and bounce, so
the paths it finds, and the received power, depend on `RadioConfig.seed` even with `deterministic=True` (which
makes a seed repeat, not the sampling vanish). This solves the frames of one `small` episode with every seed and
prints, against the first seed: the largest and median change of the received power (dB), and the frames whose
LoS flag or availability label (`P_rx >= threshold`) differ.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os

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
    parser.add_argument("--episode", type=int, default=0, help="episode of `small` (default: %(default)s)")
    parser.add_argument("--frames", type=int, default=40, help="frames solved (default: %(default)s)")
    parser.add_argument(
        "--seeds", type=int, nargs="+", default=[42, 43, 44], help="solver seeds; the first is the reference"
    )
    args = parser.parse_args()
    if len(args.seeds) < 2 or args.frames < 1:
        parser.error("give at least two --seeds and --frames >= 1")

    config = preset_config("small", num_episodes=args.episode + 1, num_frames=args.frames)
    town = build_town(config.town, config.rng(args.episode, "town"))
    traffic = simulate_traffic(town, config.traffic, args.frames, config.rng(args.episode, "traffic"))
    rain = weather_config(config.episode_weathers()[args.episode]).rain_rate_mm_h
    scene = build_episode_scene(town, traffic.boxes[0], traffic.vehicle_ids, config.radio.frequency_hz)
    power, los = {}, {}
    for seed in args.seeds:
        link = RadioLink(scene.scene, dataclasses.replace(config.radio, seed=seed), town.rsu_position, rain)
        results = []
        for t in range(args.frames):
            scene.move_vehicles(traffic.boxes[t])
            results.append(link.solve(traffic.ego_antenna[t]))
        power[seed] = np.array([r.rx_power_dbm for r in results])
        los[seed] = np.array([r.los for r in results])
    reference = args.seeds[0]
    threshold = config.radio.availability_threshold_dbm
    rows = []
    for seed in args.seeds[1:]:
        change = np.abs(power[seed] - power[reference])
        rows.append({
            "seed": seed,
            "max_abs_change_db": round(float(change.max()), 3),
            "median_abs_change_db": round(float(np.median(change)), 3),
            "frames_los_differs": int(np.sum(los[seed] != los[reference])),
            "frames_availability_differs": int(np.sum((power[seed] >= threshold) != (power[reference] >= threshold))),
        })  # fmt: skip
    print(json.dumps({
        "episode": args.episode,
        "frames": args.frames,
        "reference_seed": reference,
        "reference_power_dbm_range": [round(float(power[reference].min()), 2), round(float(power[reference].max()), 2)],
        "against_reference": rows,
    }, indent=1))  # fmt: skip


if __name__ == "__main__":
    main()
