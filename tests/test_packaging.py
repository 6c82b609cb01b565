"""A regular (non-editable) wheel of the package ships the card templates, and cards render from it.

The wheel is built from a copy of the sources (so the shared checkout gets no `build/` folder), unpacked into a
temporary folder (a pure-Python wheel unpacked is what `pip install` puts in site-packages) and imported from
there in a fresh interpreter whose working directory is not the checkout.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import pytest

from bev_connector.hub_cards import CARD_TEMPLATES, read_card_template

REPO_ROOT = Path(__file__).resolve().parents[1]
PACKAGED_TEMPLATES = [f"bev_connector/hub_cards/{name}" for name in CARD_TEMPLATES]


@pytest.fixture(scope="module")
def wheel_path(tmp_path_factory) -> Path:
    """Build `bev_connector-*.whl` with pip (no network: the build backend is the installed setuptools)."""
    source = tmp_path_factory.mktemp("source")
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO_ROOT / name, source / name)
    shutil.copytree(
        REPO_ROOT / "bev_connector",
        source / "bev_connector",
        ignore=shutil.ignore_patterns("__pycache__", "*.pyc"),
    )
    out = tmp_path_factory.mktemp("wheelhouse")
    command = [sys.executable, "-m", "pip", "wheel", str(source), "--no-deps", "--no-build-isolation"]
    command += ["--no-index", "--quiet", "-w", str(out)]
    result = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, f"pip wheel failed:\n{result.stdout}\n{result.stderr}"
    wheels = sorted(out.glob("bev_connector-*.whl"))
    assert len(wheels) == 1, f"expected one wheel, found {wheels}"
    return wheels[0]


def test_wheel_contains_the_card_templates(wheel_path: Path):
    with zipfile.ZipFile(wheel_path) as wheel:
        names = set(wheel.namelist())
        for name in PACKAGED_TEMPLATES:
            assert name in names, f"{name} missing from {wheel_path.name}"
            assert wheel.read(name).decode("utf-8") == (REPO_ROOT / name).read_text(encoding="utf-8")
    assert "bev_connector/py.typed" in names
    assert not any(n.startswith("hub_cards/") for n in names), "templates must live inside the package"


def test_cards_render_from_the_installed_wheel(wheel_path: Path, tmp_path: Path):
    site = tmp_path / "site-packages"
    with zipfile.ZipFile(wheel_path) as wheel:
        wheel.extractall(site)
    script = textwrap.dedent(
        """
        import bev_connector
        from bev_connector import BevConnectorConfig
        from bev_connector.hub import render_model_card
        from bev_connector.sim.card import render_dataset_card
        from bev_connector.sim.config import preset_config

        print(bev_connector.__file__)
        card = render_model_card(BevConnectorConfig(backbone_name_or_path="tiny:llama", llm_hidden_size=32))
        assert card.data.library_name == "bev-connector", card.data
        assert 'BevInjectedModel.from_pretrained("path/to/connector", backbone)' in card.text, card.text

        config = preset_config("smoke")
        summary = {
            "samples_per_split": {"train": 12, "validation": 3, "test": 3},
            "visibility": {},
            "label_balance": {"los": {"all": {"neg": 5, "pos": 13}}},
            "split_episodes": {"train": [0], "validation": [1], "test": [2]},
            "dataset_size_mb": 1.5,
            "mean_episode_size_mb": 0.5,
        }
        dataset_card = render_dataset_card(config, summary)
        assert dataset_card.data.pretty_name == "bev-connector simulated V2I (smoke)", dataset_card.data
        assert "los 5 / 13" in dataset_card.text, dataset_card.text
        assert "train: 12, validation: 3, test: 3" in dataset_card.text, dataset_card.text
        """
    )
    # Only the unpacked wheel on the path: the checkout's folder must not be importable (cwd is tmp_path).
    env = {**os.environ, "PYTHONPATH": str(site), "OMP_NUM_THREADS": "1"}
    result = subprocess.run(
        [sys.executable, "-c", script], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, f"rendering from the wheel failed:\n{result.stdout}\n{result.stderr}"
    imported_from = Path(result.stdout.strip().splitlines()[0])
    assert imported_from.is_relative_to(site), f"imported {imported_from}, not the unpacked wheel"


def test_unknown_template_name_is_refused():
    with pytest.raises(ValueError, match="card template name must be one of"):
        read_card_template("modelcard.md")
