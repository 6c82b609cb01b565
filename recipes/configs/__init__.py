"""The training recipes' YAML files, shipped in the wheel as `bev_connector.recipe_configs`.

`resolve_recipe_config` finds them by name (`smollm2`, `tiny.yaml`, `recipes/configs/smollm2.yaml`), so the
experiment presets and `bev-connector train --config NAME` work from an installed wheel, outside a checkout.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path, PurePath


def packaged_recipe_configs() -> list[str]:
    """Names (without `.yaml`) of the recipe configs shipped with the package."""
    return sorted(p.name[: -len(".yaml")] for p in files(__name__).iterdir() if p.name.endswith(".yaml"))


def resolve_recipe_config(name_or_path: str | PurePath) -> Path:
    """The YAML file meant by `name_or_path`.

    An existing file is returned as given. Otherwise a bare name (`smollm2`, `smollm2.yaml`) or a path of the
    form `recipes/configs/NAME.yaml` (what the presets and the documentation write) resolves to the packaged
    copy. Anything else raises a `ValueError` that lists the packaged names.
    """
    path = Path(name_or_path)
    if path.is_file():
        return path
    stem = path.name[: -len(".yaml")] if path.name.endswith(".yaml") else path.name
    by_name = len(path.parts) == 1 or path.parent.as_posix().endswith("recipes/configs")
    if by_name and stem in packaged_recipe_configs():
        return Path(str(files(__name__).joinpath(f"{stem}.yaml")))
    raise ValueError(
        f"--config {str(name_or_path)!r}: no such file, and not a packaged recipe config "
        f"(one of {', '.join(packaged_recipe_configs())})"
    )
