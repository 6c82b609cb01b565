"""Frozen BEVFusion-style BEV encoder, its pre-training head and its feature cache."""

from transformers import AutoConfig, AutoModel

from .bev_metrics import BevIoU
from .cache import BevFeatureCache, cache_dir, encode_agent_frames, encode_dataset
from .configuration_bev_encoder import BevEncoderConfig
from .modeling_bev_encoder import (
    BevEncoder,
    BevEncoderForSemanticMap,
    BevEncoderOutput,
    BevSemanticMapOutput,
    load_frozen_encoder,
)
from .pretraining import SemanticMapCollator, SemanticMapDataset, evaluate_bev_iou, save_frozen_encoder
from .rasterize import boxes_to_agent_frame, rasterize_boxes, semantic_map
from .window import BevWindow, FramesMeta, gather_window, gather_windows, window_frames

AutoConfig.register(BevEncoderConfig.model_type, BevEncoderConfig, exist_ok=True)
AutoModel.register(BevEncoderConfig, BevEncoder, exist_ok=True)

__all__ = [
    "BevIoU",
    "SemanticMapCollator",
    "SemanticMapDataset",
    "evaluate_bev_iou",
    "save_frozen_encoder",
    "boxes_to_agent_frame",
    "rasterize_boxes",
    "semantic_map",
    "BevFeatureCache",
    "BevWindow",
    "FramesMeta",
    "cache_dir",
    "encode_agent_frames",
    "encode_dataset",
    "gather_window",
    "gather_windows",
    "window_frames",
    "BevEncoder",
    "BevEncoderConfig",
    "BevEncoderForSemanticMap",
    "BevEncoderOutput",
    "BevSemanticMapOutput",
    "load_frozen_encoder",
]
