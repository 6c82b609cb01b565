"""bev-connector: collaborative bird's-eye-view perception for frozen Hugging Face (M)LLMs.

    >>> from bev_connector import attach
    >>> model = attach(llm, tokenizer=tokenizer)      # a frozen LLM + a trainable BEV-injection connector

Importing the package is light: the connector, the wrapper and the prompt helpers are imported on first use,
and nothing here imports the simulator.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from .configuration_bev_connector import BevConnectorConfig

# public name -> module that defines it (imported on first access, PEP 562)
_LAZY = {
    "attach": "injection",
    "BevInjectedModel": "injection",
    "BevInjectedOutput": "injection",
    "BevInjectionConnector": "modeling_bev_connector",
    "BevConnectorOutput": "modeling_bev_connector",
    "component_parameter_counts": "modeling_bev_connector",
    "PLACEHOLDER_TOKEN": "prompting",
    "add_placeholder_token": "prompting",
    "expand_placeholders": "prompting",
    "format_prompt": "prompting",
    "encode_examples": "prompting",
}

__all__ = [
    "BevConnectorConfig",
    "attach",
    "BevInjectedModel",
    "BevInjectedOutput",
    "BevInjectionConnector",
    "BevConnectorOutput",
    "component_parameter_counts",
    "PLACEHOLDER_TOKEN",
    "add_placeholder_token",
    "expand_placeholders",
    "format_prompt",
    "encode_examples",
]
__version__ = "0.1.0"

if TYPE_CHECKING:  # pragma: no cover
    from .injection import BevInjectedModel, BevInjectedOutput, attach
    from .modeling_bev_connector import BevConnectorOutput, BevInjectionConnector, component_parameter_counts
    from .prompting import (
        PLACEHOLDER_TOKEN,
        add_placeholder_token,
        encode_examples,
        expand_placeholders,
        format_prompt,
    )


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
