"""`bev-connector show`: the PNG of chosen frames from a dataset folder in the layout of docs/data_format.md."""

from __future__ import annotations

import numpy as np
import PIL.Image
import pytest
from show_dataset import EGO_FRONT_COLOR, build_show_dataset

from bev_connector.cli import main
from bev_connector.sim.show import (
    STATE_COLORS,
    _draw_bev,
    lidar_points_world,
    link_state,
    load_episode,
    render_show,
)


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    return build_show_dataset(tmp_path_factory.mktemp("show_dataset"))


def has_color(
    image: np.ndarray, color: tuple[int, int, int] | str, tolerance: int = 12, min_pixels: int = 20
) -> bool:
    if isinstance(color, str):
        color = tuple(int(color[i : i + 2], 16) for i in (1, 3, 5))
    close = np.all(np.abs(image[..., :3].astype(int) - np.array(color)) <= tolerance, axis=-1)
    return int(close.sum()) >= min_pixels


def test_link_state():
    assert link_state({"los": False, "label_blockage": -1}) == "NLoS"
    assert link_state({"los": True, "label_blockage": 1}) == "about to be blocked"
    assert link_state({"los": True, "label_blockage": 0}) == "LoS"


def test_lidar_points_placed_with_the_true_pose():
    # agent at (10, 5) heading north (yaw 90 deg): its forward point (2, 0) is 2 m north of it, its left (0, 1) west
    row = {
        "lidar_points": [[2.0, 0.0, 0.5, 0.3], [0.0, 1.0, 0.5, 0.3]],
        "pose_true": [10, 5, 0, 0, 0, np.pi / 2],
    }
    np.testing.assert_allclose(lidar_points_world(row), [[10.0, 7.0], [9.0, 5.0]], atol=1e-9)


def test_load_episode_reads_the_three_tables(dataset_dir):
    record = load_episode(dataset_dir, 0)
    assert record.frame_indices == list(range(8))
    assert record.agent(3, 1)["vehicle_id"] == 1 and record.agent(3, 2) is None
    assert record.agent_vehicles[3] == {0: (0, True), 1: (1, False)}


def test_bev_titles_name_state_blocker_and_obstruction(dataset_dir):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    record = load_episode(dataset_dir, 0)
    figure, ax = plt.subplots()
    titles = []
    for frame in (0, 2, 4):
        ax.clear()
        _draw_bev(ax, record, frame, None)
        titles.append(ax.get_title())
    plt.close(figure)
    assert titles[0] == "frame 0 (0.0 s): LoS, -62.0 dBm"
    assert titles[1] == "frame 2 (0.2 s): about to be blocked, -64.0 dBm\nbus #2 in 2 step(s)"
    assert titles[2] == "frame 4 (0.4 s): NLoS, -95.0 dBm\nobstructed by bus #2"


def test_png_shows_ray_states_and_camera_views(dataset_dir, tmp_path):
    # frame 0: LoS, frame 2: about to be blocked, frame 4: NLoS
    out = render_show(dataset_dir, 0, [0, 2, 4], tmp_path / "sub" / "show.png", helper=1)
    image = np.asarray(PIL.Image.open(out).convert("RGB"))
    assert image.shape[0] > 500 and image.shape[1] > 800
    for state in ("LoS", "NLoS", "about to be blocked"):
        assert has_color(image, STATE_COLORS[state]), state
    assert has_color(image, EGO_FRONT_COLOR, tolerance=3, min_pixels=200)  # the ego's front camera view
    only_los = np.asarray(
        PIL.Image.open(render_show(dataset_dir, 0, [0], tmp_path / "los.png")).convert("RGB")
    )
    assert has_color(only_los, STATE_COLORS["LoS"]) and not has_color(
        only_los, STATE_COLORS["about to be blocked"]
    )


def test_cli_writes_png_and_reports_bad_input(dataset_dir, tmp_path, capsys):
    out = tmp_path / "cli.png"
    assert main(["show", str(dataset_dir), "--episode", "0", "--frames", "1", "5", "--out", str(out)]) == 0
    assert out.stat().st_size > 10_000
    assert main(["show", str(dataset_dir), "--episode", "3", "--out", str(tmp_path / "x.png")]) == 2
    assert "episodes present are [0]" in capsys.readouterr().err
    assert main(["show", str(dataset_dir), "--frames", "99", "--out", str(tmp_path / "x.png")]) == 2
    assert "not in episode 0" in capsys.readouterr().err
    assert main(["show", str(tmp_path / "nowhere"), "--out", str(tmp_path / "x.png")]) == 2
    assert "lacks" in capsys.readouterr().err
    assert main(["show", str(dataset_dir), "--out", str(tmp_path / "x.jpg")]) == 2
