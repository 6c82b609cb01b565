"""Dataset card of a simulated dataset, rendered with huggingface_hub from the template shipped in the
package, `hub_cards/dataset_card.md`."""

from __future__ import annotations

from typing import Any

from ..hub_cards import DATASET_CARD_TEMPLATE, read_card_template
from .config import SimulationConfig
from .shares import format_shares


def _fmt_share(value: float | None) -> str:
    return "n/a (no vehicle blockage event)" if value is None else f"{100 * value:.1f} %"


def render_dataset_card(config: SimulationConfig, summary: dict[str, Any]):
    """A `huggingface_hub.DatasetCard` for a dataset with this config and run summary."""
    from huggingface_hub import DatasetCard, DatasetCardData

    size_category = "n<1K" if summary["samples_per_split"]["train"] < 1000 else "1K<n<10K"
    card_data = DatasetCardData(
        license="apache-2.0",
        pretty_name=f"bev-connector simulated V2I ({config.preset})",
        task_categories=["visual-question-answering", "text-generation"],
        tags=["v2i", "v2x", "mmwave", "ray-tracing", "sionna", "lidar", "bev", "synthetic"],
        size_categories=[size_category],
        configs=[
            {"config_name": t, "data_dir": t} for t in ("samples", "frames", "agent_frames", "episodes")
        ],
    )
    all_vis = [v for v in summary["visibility"].values() if v["vehicle_blockage_events"]]
    events = sum(v["vehicle_blockage_events"] for v in all_vis)

    def pooled(key: str) -> float | None:
        if not events:
            return None
        return sum(v[key] * v["vehicle_blockage_events"] for v in all_vis) / events

    balance = summary["label_balance"]
    shares_text = "not computed"
    if "shares" in summary:
        shares_text = "\n".join(f"- {line}" for line in format_shares(summary["shares"]))
    vers = package_versions()
    return DatasetCard.from_template(
        card_data,
        template_str=read_card_template(DATASET_CARD_TEMPLATE),
        pretty_name=card_data.pretty_name,
        preset=config.preset,
        num_helpers=config.traffic.num_helpers,
        num_cameras=len(config.cameras.cameras),
        camera_names=", ".join(config.cameras.camera_names),
        image_size=f"{config.cameras.width} x {config.cameras.height}",
        mitsuba_version=vers["mitsuba"],
        sionna_version=vers["sionna-rt"],
        lidar_beams=config.lidar.beams,
        lidar_azimuths=config.lidar.azimuths,
        frequency_ghz=f"{config.radio.frequency_hz / 1e9:g}",
        max_depth=config.radio.max_depth,
        threshold_dbm=f"{config.radio.availability_threshold_dbm:g}",
        horizon=config.blockage_horizon,
        num_episodes=config.num_episodes,
        weather_counts=", ".join(f"{v} {k}" for k, v in config.weather_counts.items() if v),
        num_frames=config.num_frames,
        split_counts=", ".join(f"{s}: {len(e)} episodes" for s, e in summary["split_episodes"].items()),
        sample_counts=", ".join(f"{s}: {n}" for s, n in summary["samples_per_split"].items()),
        label_balance="; ".join(
            f"{task} {per['all']['neg']} / {per['all']['pos']}"
            for task, per in balance.items()
            if "all" in per
        ),
        ego_visibility=_fmt_share(pooled("share_hit_by_ego_lidar")),
        helper_visibility=_fmt_share(pooled("share_hit_by_a_helper_lidar")),
        size_mb=summary["dataset_size_mb"],
        size_per_episode_mb=summary["mean_episode_size_mb"],
        tx_power_dbm=config.radio.tx_power_dbm,
        tx_gain_dbi=config.radio.tx_gain_dbi,
        rx_gain_dbi=config.radio.rx_gain_dbi,
        shares=shares_text,
        evidence_min_points=config.evidence_min_points,
        evidence_window=f"t-{config.evidence_window_frames - 1} .. t" if config.evidence_window_frames > 1 else "t",
    )


def package_versions() -> dict[str, str]:
    """Versions of the packages that make the data, as `simulation.json` and the dataset card record them."""
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for package in ("bev-connector", "sionna-rt", "mitsuba", "drjit", "datasets", "numpy"):
        try:
            out[package] = version(package)
        except PackageNotFoundError:
            out[package] = "not installed"
    return out
