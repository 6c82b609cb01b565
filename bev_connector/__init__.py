"""bev-connector: collaborative bird's-eye-view perception for frozen Hugging Face (M)LLMs."""

from .configuration_bev_connector import BevConnectorConfig

__all__ = ["BevConnectorConfig"]
__version__ = "0.1.0"
