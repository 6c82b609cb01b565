"""A regular (non-editable) wheel of the package ships the card templates and the recipe configs, cards render
from it, and the installed wheel runs the smoke experiments outside the checkout.

The wheel is built from a copy of the sources (so the shared checkout gets no `build/` folder). It is unpacked into
a temporary folder (a pure-Python wheel unpacked is what `pip install` puts in site-packages) for the quick checks,
and installed with pip into a fresh virtual environment for the end-to-end run.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import textwrap
import zipfile
from pathlib import Path

import pytest
from bev_connector.hub_cards import CARD_TEMPLATES, read_card_template
from bev_connector.recipe_configs import packaged_recipe_configs, resolve_recipe_config

REPO_ROOT = Path(__file__).resolve().parents[1]
PACKAGED_TEMPLATES = {
    f"bev_connector/hub_cards/{name}": REPO_ROOT / "hub_cards" / name for name in CARD_TEMPLATES
}
PACKAGED_CONFIGS = {
    f"bev_connector/recipe_configs/{path.name}": path
    for path in sorted((REPO_ROOT / "recipes/configs").glob("*.yaml"))
}
# what the wheel is built from: the package and the two folders mapped into it (pyproject.toml's package-dir)
SOURCES = ("bev_connector", "hub_cards", "recipes/configs")


@pytest.fixture(scope="module")
def wheel_path(tmp_path_factory) -> Path:
    """Build `bev_connector-*.whl` with pip (no network: the build backend is the installed setuptools)."""
    source = tmp_path_factory.mktemp("source")
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO_ROOT / name, source / name)
    for folder in SOURCES:
        shutil.copytree(
            REPO_ROOT / folder, source / folder, ignore=shutil.ignore_patterns("__pycache__", "*.pyc")
        )
    out = tmp_path_factory.mktemp("wheelhouse")
    command = [sys.executable, "-m", "pip", "wheel", str(source), "--no-deps", "--no-build-isolation"]
    command += ["--no-index", "--quiet", "-w", str(out)]
    result = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, f"pip wheel failed:\n{result.stdout}\n{result.stderr}"
    wheels = sorted(out.glob("bev_connector-*.whl"))
    assert len(wheels) == 1, f"expected one wheel, found {wheels}"
    return wheels[0]


def test_wheel_contains_the_card_templates_and_the_recipe_configs(wheel_path: Path):
    assert len(PACKAGED_CONFIGS) >= 5 and "bev_connector/recipe_configs/smollm2.yaml" in PACKAGED_CONFIGS
    with zipfile.ZipFile(wheel_path) as wheel:
        names = set(wheel.namelist())
        for name, source in {**PACKAGED_TEMPLATES, **PACKAGED_CONFIGS}.items():
            assert name in names, f"{name} missing from {wheel_path.name}"
            assert wheel.read(name).decode("utf-8") == source.read_text(encoding="utf-8"), name
    assert "bev_connector/py.typed" in names
    # the top-level folders are mapped into the package, never installed beside it
    assert not any(n.startswith(("hub_cards/", "recipes/")) for n in names)
    assert (REPO_ROOT / "hub_cards").is_dir() and not (REPO_ROOT / "bev_connector" / "hub_cards").exists()


def test_recipe_configs_resolve_by_name_and_path(tmp_path: Path, monkeypatch):
    assert set(packaged_recipe_configs()) == {Path(name).stem for name in PACKAGED_CONFIGS}
    monkeypatch.chdir(tmp_path)  # outside the checkout, where recipes/configs/ is not a folder
    packaged = resolve_recipe_config("smollm2")
    assert packaged.read_text() == (REPO_ROOT / "recipes/configs/smollm2.yaml").read_text()
    assert resolve_recipe_config("recipes/configs/tiny.yaml") == resolve_recipe_config("tiny.yaml")
    own = tmp_path / "mine.yaml"
    own.write_text("max_steps: 3\n")
    assert resolve_recipe_config(own) == own
    with pytest.raises(ValueError, match=r"--config 'elsewhere/tiny.yaml': no such file.*one of .*smollm2"):
        resolve_recipe_config("elsewhere/tiny.yaml")  # another folder's missing file is not silently replaced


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


def _fresh_venv_with_the_wheel(wheel_path: Path, root: Path) -> Path:
    """A new virtual environment with the wheel pip-installed into it; returns its `bin/` folder.

    The dependencies (torch, transformers, Sionna RT, ...) are this environment's, reached through a `.pth` file,
    because nothing can be downloaded here; bev_connector itself comes only from the wheel.
    """
    venv = root / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    python = venv / "bin" / "python"
    site = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True, capture_output=True, text=True,
    ).stdout.strip()  # fmt: skip
    Path(site, "dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    install = [sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "--no-index",
               "--quiet", str(wheel_path)]  # fmt: skip
    result = subprocess.run(install, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, f"pip install of the wheel failed:\n{result.stdout}\n{result.stderr}"
    return venv / "bin"


def test_the_installed_wheel_runs_the_smoke_experiments_outside_the_checkout(
    wheel_path: Path, tmp_path: Path
):
    bin_dir = _fresh_venv_with_the_wheel(wheel_path, tmp_path)
    work = tmp_path / "work"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "DRJIT_LIBLLVM_PATH")}
    env.update(OMP_NUM_THREADS="1", HF_HUB_OFFLINE="1", DRJIT_CACHE_DIR=str(tmp_path / "drjit"))
    where = subprocess.run(
        [str(bin_dir / "python"), "-c", "import bev_connector; print(bev_connector.__file__)"],
        cwd=work, env=env, capture_output=True, text=True, check=True,
    ).stdout.strip()  # fmt: skip
    assert Path(where).is_relative_to(tmp_path / "venv"), f"imported {where}, not the installed wheel"
    command = [
        str(bin_dir / "bev-connector"),
        "experiments",
        "--preset",
        "smoke",
        "--out",
        "smoke",
        "--no-progress",
    ]
    result = subprocess.run(command, cwd=work, env=env, capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, (
        f"bev-connector experiments failed:\n{result.stdout[-3000:]}\n{result.stderr[-5000:]}"
    )
    for name in ("results.json", "report.md", "fig3_helpers.png"):
        assert (work / "smoke" / name).is_file(), name
    assert "## Table I" in (work / "smoke" / "report.md").read_text()
