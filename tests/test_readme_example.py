"""The README's "Python API" example runs as written."""

from __future__ import annotations

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def python_api_example() -> str:
    """The first ```python block under the README's "## Python API" heading."""
    text = README.read_text(encoding="utf-8")
    section = re.search(r"^## Python API\n(.*?)(?=^## |\Z)", text, flags=re.M | re.S)
    assert section, "README.md has no '## Python API' section"
    block = re.search(r"```python\n(.*?)```", section.group(1), flags=re.S)
    assert block, "the README's Python API section has no python code block"
    return block.group(1)


def test_readme_python_api_example_runs(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # the example writes ./my-connector
    namespace: dict = {}
    exec(compile(python_api_example(), str(README), "exec"), namespace)
    assert sorted(p.name for p in (tmp_path / "my-connector").iterdir()) == [
        "config.json",
        "model.safetensors",
    ]
    model = namespace["model"]
    assert type(model).__name__ == "BevInjectedModel" and not model.training
    printed = capsys.readouterr().out
    assert "trainable parameters, 9 injected tokens" in printed  # 2 x 2 ego + 4 BEV + 1 link token
