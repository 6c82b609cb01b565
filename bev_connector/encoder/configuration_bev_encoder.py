"""Configuration of the frozen BEVFusion-style BEV encoder."""

from __future__ import annotations

from typing import Any

from transformers import PretrainedConfig

ENCODER_MODALITIES = ("camera+lidar", "camera", "lidar")
LIDAR_REDUCTIONS = ("max", "mean")

DEFAULT_SEMANTIC_CLASSES = ("background", "building", "car", "large_vehicle")
# Source class names of `vehicle_classes` / `static_classes` -> class of the pre-training map. A static class
# not listed here counts as a building (walls, kiosks and other static boxes block the view the same way).
DEFAULT_CLASS_MAPPING = {
    "building": "building",
    "car": "car",
    "van": "large_vehicle",
    "truck": "large_vehicle",
    "bus": "large_vehicle",
}


class BevEncoderConfig(PretrainedConfig):
    r"""Configuration of [`BevEncoder`]: camera lift-splat + LiDAR pillars + ConvFuser -> one agent's BEV map.

    The encoder maps the sensors of one agent at one frame (N_c RGB views with their intrinsics and
    `T_agent_camera` extrinsics, a LiDAR sweep in the agent frame) to a BEV feature map `[C, H, W]` on the
    agent-centred grid of docs/data_format.md. It is pre-trained on a BEV class map and then frozen.

    Args:
        modality (`str`, defaults to `"camera+lidar"`):
            Sensors used: `"camera+lidar"` (both branches and the ConvFuser), `"camera"` or `"lidar"` (one branch;
            the other's parameters do not exist).
        bev_channels (`int`, defaults to 32):
            Channels `C` of the output map (the connector's `bev_channels`).
        bev_height (`int`, defaults to 64):
            Rows `H` of the grid; row 0 is the far front (`x = +bev_range_m`).
        bev_width (`int`, defaults to 64):
            Columns `W` of the grid; column 0 is the far left (`y = +bev_range_m`). Must equal `bev_height`.
        bev_range_m (`float`, defaults to 64.0):
            Half extent of the square grid in metres: it covers `x, y` in `[-r, r]` (cells of `2r/H` metres).
        z_min_m (`float`, defaults to -3.0):
            Lowest height (agent frame) of a LiDAR point or a lifted camera point that is kept.
        z_max_m (`float`, defaults to 6.0):
            Highest height (agent frame) of a LiDAR point or a lifted camera point that is kept.
        image_mean (`list[float]`, defaults to ImageNet's):
            Per-channel mean subtracted from RGB images scaled to `[0, 1]`.
        image_std (`list[float]`, defaults to ImageNet's):
            Per-channel standard deviation dividing the RGB images.
        camera_backbone_channels (`list[int]`, defaults to `[16, 32, 64]`):
            Output channels of the stride-2 stages of the image CNN (shared by all views). The feature stride is
            `2 ** len(camera_backbone_channels)`; image sides must be divisible by it.
        camera_channels (`int`, defaults to 32):
            Channels of the lifted camera features and of the camera BEV map.
        num_depth_bins (`int`, defaults to 32):
            Depth bins `D` of the learned per-pixel depth distribution.
        depth_min_m (`float`, defaults to 1.0):
            Centre of the nearest depth bin (depth along the optical axis, metres).
        depth_max_m (`float`, defaults to 64.0):
            Centre of the farthest depth bin; bins are spaced linearly in between.
        lidar_point_channels (`int`, defaults to 32):
            Width of the per-point MLP on `(x, y, z, intensity, offsets to the pillar mean, offsets to the cell
            centre)`.
        lidar_reduce (`str`, defaults to `"max"`):
            How point features are pooled into their pillar (grid cell): `"max"` or `"mean"`.
        lidar_channels (`int`, defaults to 32):
            Channels of the LiDAR BEV map after its convolutions.
        lidar_num_convs (`int`, defaults to 2):
            Conv3x3 + BN + ReLU layers applied to the scattered pillar map.
        bev_backbone_layers (`int`, defaults to 2):
            Residual Conv3x3 blocks applied after the ConvFuser (0 for none).
        semantic_classes (`list[str]`, defaults to `["background", "building", "car", "large_vehicle"]`):
            Classes of the pre-training BEV map; index 0 must be the background.
        class_mapping (`dict[str, str]`, *optional*):
            Simulator class name (`vehicle_classes`, `static_classes`) -> entry of `semantic_classes`. Static
            classes not listed map to `"building"` when that class exists; vehicle classes not listed are an error.
        head_channels (`int`, defaults to 32):
            Hidden channels of the pre-training segmentation head.
        class_weights (`list[float]`, *optional*):
            Cross-entropy weight per semantic class during pre-training (rare small vehicles need more weight
            than the background). Defaults to `[1.0, 1.0, 4.0, 4.0]` for the default classes, ones otherwise.
    """

    model_type = "bev_encoder"

    def __init__(
        self,
        modality: str = "camera+lidar",
        bev_channels: int = 32,
        bev_height: int = 64,
        bev_width: int = 64,
        bev_range_m: float = 64.0,
        z_min_m: float = -3.0,
        z_max_m: float = 6.0,
        image_mean: list[float] | None = None,
        image_std: list[float] | None = None,
        camera_backbone_channels: list[int] | None = None,
        camera_channels: int = 32,
        num_depth_bins: int = 32,
        depth_min_m: float = 1.0,
        depth_max_m: float = 64.0,
        lidar_point_channels: int = 32,
        lidar_reduce: str = "max",
        lidar_channels: int = 32,
        lidar_num_convs: int = 2,
        bev_backbone_layers: int = 2,
        semantic_classes: list[str] | None = None,
        class_mapping: dict[str, str] | None = None,
        head_channels: int = 32,
        class_weights: list[float] | None = None,
        **kwargs: Any,
    ) -> None:
        self.modality = modality
        self.bev_channels = bev_channels
        self.bev_height = bev_height
        self.bev_width = bev_width
        self.bev_range_m = float(bev_range_m)
        self.z_min_m = float(z_min_m)
        self.z_max_m = float(z_max_m)
        self.image_mean = list(image_mean) if image_mean is not None else [0.485, 0.456, 0.406]
        self.image_std = list(image_std) if image_std is not None else [0.229, 0.224, 0.225]
        self.camera_backbone_channels = (
            list(camera_backbone_channels) if camera_backbone_channels is not None else [16, 32, 64]
        )
        self.camera_channels = camera_channels
        self.num_depth_bins = num_depth_bins
        self.depth_min_m = float(depth_min_m)
        self.depth_max_m = float(depth_max_m)
        self.lidar_point_channels = lidar_point_channels
        self.lidar_reduce = lidar_reduce
        self.lidar_channels = lidar_channels
        self.lidar_num_convs = lidar_num_convs
        self.bev_backbone_layers = bev_backbone_layers
        self.semantic_classes = (
            list(semantic_classes) if semantic_classes is not None else list(DEFAULT_SEMANTIC_CLASSES)
        )
        self.class_mapping = dict(class_mapping) if class_mapping is not None else dict(DEFAULT_CLASS_MAPPING)
        self.head_channels = head_channels
        if class_weights is None:
            default = tuple(self.semantic_classes) == DEFAULT_SEMANTIC_CLASSES
            class_weights = [1.0, 1.0, 4.0, 4.0] if default else [1.0] * len(self.semantic_classes)
        self.class_weights = [float(w) for w in class_weights]
        super().__init__(**kwargs)
        self.validate()

    @property
    def uses_camera(self) -> bool:
        """The camera branch exists."""
        return "camera" in self.modality

    @property
    def uses_lidar(self) -> bool:
        """The LiDAR branch exists."""
        return "lidar" in self.modality

    @property
    def bev_resolution_m(self) -> float:
        """Cell size of the grid in metres."""
        return 2.0 * self.bev_range_m / self.bev_height

    @property
    def camera_feature_stride(self) -> int:
        """Downsampling of the image CNN: image pixels per feature pixel along each side."""
        return 2 ** len(self.camera_backbone_channels)

    @property
    def num_semantic_classes(self) -> int:
        """Classes of the pre-training map, background included."""
        return len(self.semantic_classes)

    def validate(self) -> None:
        """Raise a `ValueError` naming the first field whose value cannot work."""
        positive = [
            "bev_channels", "bev_height", "bev_width", "camera_channels", "num_depth_bins",
            "lidar_point_channels", "lidar_channels", "head_channels",
        ]  # fmt: skip
        for name in positive:
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise ValueError(f"BevEncoderConfig.{name} must be a positive integer, got {value!r}")
        for name in ("lidar_num_convs", "bev_backbone_layers"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise ValueError(f"BevEncoderConfig.{name} must be a non-negative integer, got {value!r}")
        if self.modality not in ENCODER_MODALITIES:
            raise ValueError(
                f"BevEncoderConfig.modality must be one of {ENCODER_MODALITIES}, got {self.modality!r}"
            )
        if self.lidar_reduce not in LIDAR_REDUCTIONS:
            raise ValueError(
                f"BevEncoderConfig.lidar_reduce must be one of {LIDAR_REDUCTIONS}, got {self.lidar_reduce!r}"
            )
        if self.bev_height != self.bev_width:
            raise ValueError(
                f"BevEncoderConfig needs a square BEV grid: bev_height={self.bev_height}, bev_width={self.bev_width}"
            )
        if not self.bev_range_m > 0:
            raise ValueError(f"BevEncoderConfig.bev_range_m must be > 0 metres, got {self.bev_range_m!r}")
        if not self.z_min_m < self.z_max_m:
            raise ValueError(
                f"BevEncoderConfig needs z_min_m < z_max_m, got {self.z_min_m} and {self.z_max_m}"
            )
        if not 0 < self.depth_min_m < self.depth_max_m:
            raise ValueError(
                f"BevEncoderConfig needs 0 < depth_min_m < depth_max_m, got {self.depth_min_m} and {self.depth_max_m}"
            )
        if len(self.image_mean) != 3 or len(self.image_std) != 3 or min(self.image_std) <= 0:
            raise ValueError(
                "BevEncoderConfig.image_mean and image_std must hold 3 values (RGB), std > 0; got "
                f"{self.image_mean} and {self.image_std}"
            )
        if not self.camera_backbone_channels or any(
            not isinstance(c, int) or c <= 0 for c in self.camera_backbone_channels
        ):
            raise ValueError(
                "BevEncoderConfig.camera_backbone_channels must be a non-empty list of positive integers, got "
                f"{self.camera_backbone_channels!r}"
            )
        if len(self.semantic_classes) < 2 or self.semantic_classes[0] != "background":
            raise ValueError(
                "BevEncoderConfig.semantic_classes must start with 'background' and hold at least 2 classes, got "
                f"{self.semantic_classes!r}"
            )
        unknown = sorted(set(self.class_mapping.values()) - set(self.semantic_classes))
        if unknown:
            raise ValueError(
                f"BevEncoderConfig.class_mapping maps to {unknown}, which are not in semantic_classes "
                f"{self.semantic_classes}"
            )
        if len(self.class_weights) != len(self.semantic_classes) or min(self.class_weights) < 0:
            raise ValueError(
                f"BevEncoderConfig.class_weights needs one non-negative weight per semantic class "
                f"({len(self.semantic_classes)}), got {self.class_weights!r}"
            )
