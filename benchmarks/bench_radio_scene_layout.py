"""Radio solve time against the radio scene's layout: one shape per object, or the simulator's merged meshes.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_radio_scene_layout.py [--episodes 4] [--frames 20]

For each of the first `--episodes` episodes of the `small` preset it builds the RSU -> ego link twice: in a scene
with one PLY mesh per box (ground, every building and pole, every vehicle: about 75 shapes, the layout before
`scene.py` merged them) and in the simulator's own `build_episode_scene` (ground, one mesh per static material,
one mesh of all vehicles: about 6 shapes). It moves the vehicles frame by frame and solves with the simulator's
`RadioLink` in both, one layout after the other per episode (the order alternates between episodes; only one
scene is alive at a time, since every registered shape adds to a solve's tracing), and checks that every frame's
link is identical (power, LoS flag, path count and path summary). Prints the median process-CPU milliseconds per
solve for each layout and their ratio; the first solve of every scene (kernel compilation) is left out.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import tempfile
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

import bev_connector.sim  # noqa: E402, F401  (finds libLLVM before Dr.Jit loads)
from bev_connector.sim.config import preset_config  # noqa: E402
from bev_connector.sim.meshes import box_mesh, write_ply  # noqa: E402
from bev_connector.sim.radio import RadioLink  # noqa: E402
from bev_connector.sim.scene import VEHICLE_MATERIAL, _xml, build_episode_scene  # noqa: E402
from bev_connector.sim.town import GROUND_MATERIAL, build_town  # noqa: E402
from bev_connector.sim.traffic import simulate_traffic  # noqa: E402
from bev_connector.sim.weather import weather_config  # noqa: E402


class PerObjectScene:
    """The same town and vehicles with one mesh per box; `move_vehicles` writes each vehicle's vertices."""

    def __init__(self, town, vehicle_boxes: np.ndarray, vehicle_ids: np.ndarray, frequency_hz: float):
        from sionna.rt import load_scene

        with tempfile.TemporaryDirectory() as folder:
            shapes = []

            def add(name: str, material: str, vertices: np.ndarray, faces: np.ndarray) -> None:
                write_ply(os.path.join(folder, name + ".ply"), vertices, faces)
                shapes.append((name, name + ".ply", material))

            extent = town.ground_extent_m
            ground = np.array(
                [[-extent, -extent, 0], [extent, -extent, 0], [extent, extent, 0], [-extent, extent, 0]]
            )
            add("ground", GROUND_MATERIAL, ground, np.array([[0, 1, 2], [0, 2, 3]]))
            for box, sid, material in zip(
                town.static_boxes, town.static_ids, town.static_materials, strict=True
            ):
                add(f"static-{int(sid)}", material, *box_mesh(box[:3], box[3:6], float(box[6])))
            for box, vid in zip(vehicle_boxes, vehicle_ids, strict=True):
                add(f"vehicle-{int(vid)}", VEHICLE_MATERIAL, *box_mesh(box[:3], box[3:6], float(box[6])))
            xml_path = os.path.join(folder, "scene.xml")
            with open(xml_path, "w") as handle:
                handle.write(_xml({material for _, _, material in shapes}, shapes))
            self.scene = load_scene(xml_path, merge_shapes=False)
        self.scene.frequency = float(frequency_hz)
        self._keys = [f"vehicle-{int(vid)}.vertex_positions" for vid in vehicle_ids]

    def move_vehicles(self, boxes: np.ndarray) -> None:
        import mitsuba as mi

        params = self.scene.mi_scene_params
        for key, box in zip(self._keys, np.asarray(boxes, dtype=np.float64), strict=True):
            params[key] = mi.Float(box_mesh(box[:3], box[3:6], float(box[6]))[0].reshape(-1))
        params.update()
        self.scene.scene_geometry_updated()


def solve_episode(scene, link: RadioLink, traffic, frames: int) -> tuple[list[float], list[tuple]]:
    """Process-CPU seconds of every solve and the links `(power, los, num_paths, path_summary)`."""
    times, links = [], []
    for t in range(frames):
        scene.move_vehicles(traffic.boxes[t])
        start = time.process_time()
        result = link.solve(traffic.ego_antenna[t])
        times.append(time.process_time() - start)
        links.append((result.rx_power_dbm, result.los, result.num_paths, result.path_summary))
    return times, links


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--episodes", type=int, default=4, help="episodes of `small` (default: %(default)s)")
    parser.add_argument(
        "--frames", type=int, default=20, help="solves per episode and layout (default: %(default)s)"
    )
    args = parser.parse_args()
    if args.episodes < 1 or args.frames < 2:
        parser.error("--episodes must be >= 1 and --frames >= 2")

    config = preset_config("small", num_episodes=args.episodes, num_frames=args.frames)
    times: dict[str, list[float]] = {"per_object": [], "merged": []}
    shapes: dict[str, list[int]] = {"per_object": [], "merged": []}
    mismatches = 0
    for episode, weather in enumerate(config.episode_weathers()):
        town = build_town(config.town, config.rng(episode, "town"))
        traffic = simulate_traffic(town, config.traffic, args.frames, config.rng(episode, "traffic"))
        rain = weather_config(weather).rain_rate_mm_h
        links = {}
        for layout in ("per_object", "merged") if episode % 2 == 0 else ("merged", "per_object"):
            if layout == "merged":
                scene = build_episode_scene(
                    town, traffic.boxes[0], traffic.vehicle_ids, config.radio.frequency_hz
                )
            else:
                scene = PerObjectScene(town, traffic.boxes[0], traffic.vehicle_ids, config.radio.frequency_hz)
            link = RadioLink(scene.scene, config.radio, town.rsu_position, rain)
            solve_s, links[layout] = solve_episode(scene, link, traffic, args.frames)
            times[layout].extend(solve_s[1:])
            shapes[layout].append(len(scene.scene.mi_scene.shapes()))
            del scene, link
            gc.collect()
        mismatches += sum(a != b for a, b in zip(links["per_object"], links["merged"], strict=True))
        print(json.dumps({
            "episode": episode,
            "weather": weather,
            "shapes": {k: v[-1] for k, v in shapes.items()},
            "median_ms": {k: round(1e3 * float(np.median(v[-(args.frames - 1):])), 1) for k, v in times.items()},
        }), flush=True)  # fmt: skip
    median = {k: 1e3 * float(np.median(v)) for k, v in times.items()}
    print(json.dumps({
        "solves_per_layout": len(times["merged"]),
        "median_cpu_ms_per_solve": {k: round(v, 1) for k, v in median.items()},
        "speedup_merged_vs_per_object": round(median["per_object"] / median["merged"], 2),
        "frames_with_different_links": mismatches,
        "load_average": os.getloadavg(),
    }))  # fmt: skip


if __name__ == "__main__":
    main()
