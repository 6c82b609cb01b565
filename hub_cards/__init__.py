"""Model-card and dataset-card templates (Jinja markdown for `huggingface_hub`), as `bev_connector.hub_cards`.

The folder sits at the top of the repository and pyproject.toml maps it into the package (`package-dir`), so the
templates are package data read with `importlib.resources`: found the same way in an editable install and a wheel.
"""

from __future__ import annotations

from importlib.resources import files

MODEL_CARD_TEMPLATE = "model_card.md"
DATASET_CARD_TEMPLATE = "dataset_card.md"
CARD_TEMPLATES = (MODEL_CARD_TEMPLATE, DATASET_CARD_TEMPLATE)


def read_card_template(name: str) -> str:
    """The text of the card template `name` (one of `CARD_TEMPLATES`).

    Pass it as `template_str` to `huggingface_hub.ModelCard.from_template` / `DatasetCard.from_template`.
    """
    if name not in CARD_TEMPLATES:
        raise ValueError(f"card template name must be one of {list(CARD_TEMPLATES)}, got {name!r}")
    resource = files(__name__).joinpath(name)
    if not resource.is_file():
        raise FileNotFoundError(
            f"card template {name!r} is missing from the installed package ({resource}); "
            "reinstall bev-connector (the templates are package data of bev_connector.hub_cards)"
        )
    return resource.read_text(encoding="utf-8")
