"""The BEVFusion-style BEV encoder (frozen after pre-training) and its pre-training head."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn
from transformers import PreTrainedModel
from transformers import initialization as init
from transformers.utils import ModelOutput

from .camera_branch import CameraBranch, conv_bn_relu
from .configuration_bev_encoder import BevEncoderConfig
from .lidar_branch import LidarBranch


@dataclass
class BevEncoderOutput(ModelOutput):
    """Output of [`BevEncoder`].

    Args:
        bev_features: `[B, C, H, W]` fused BEV map of each agent frame.
        camera_bev: `[B, camera_channels, H, W]` camera branch map (None without the camera branch).
        lidar_bev: `[B, lidar_channels, H, W]` LiDAR branch map (None without the LiDAR branch).
    """

    bev_features: torch.Tensor | None = None
    camera_bev: torch.Tensor | None = None
    lidar_bev: torch.Tensor | None = None


@dataclass
class BevSemanticMapOutput(ModelOutput):
    """Output of [`BevEncoderForSemanticMap`].

    Args:
        loss: weighted cross-entropy against `labels` (when given).
        logits: `[B, K, H, W]` class scores per BEV cell.
        bev_features: `[B, C, H, W]` the encoder's map.
    """

    loss: torch.Tensor | None = None
    logits: torch.Tensor | None = None
    bev_features: torch.Tensor | None = None


class ResidualBlock(nn.Module):
    """Two Conv3x3 + BN with a skip connection (the BEV backbone after the fuser)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv1 = conv_bn_relu(channels, channels)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1, bias=False)
        self.norm2 = nn.BatchNorm2d(channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(x + self.norm2(self.conv2(self.conv1(x))))


class BevEncoderPreTrainedModel(PreTrainedModel):
    """Weights initialisation and loading shared by the encoder and its pre-training head."""

    config_class = BevEncoderConfig
    base_model_prefix = "encoder"
    main_input_name = "lidar_points"

    @torch.no_grad()
    def _init_weights(self, module: nn.Module) -> None:
        if isinstance(module, nn.Conv2d):
            init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
            if module.bias is not None:
                init.zeros_(module.bias)
        elif isinstance(module, nn.Linear):
            init.kaiming_uniform_(module.weight, a=math.sqrt(5))
            if module.bias is not None:
                init.zeros_(module.bias)
        elif isinstance(module, (nn.BatchNorm1d, nn.BatchNorm2d, nn.LayerNorm)):
            init.ones_(module.weight)
            init.zeros_(module.bias)
            if getattr(module, "running_mean", None) is not None:
                init.zeros_(module.running_mean)
                init.ones_(module.running_var)
                init.zeros_(module.num_batches_tracked)


def _check_shape(
    name: str, tensor: torch.Tensor, expected: str, ndim: int, tail: tuple[int, ...] = ()
) -> None:
    if not isinstance(tensor, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor of shape {expected}, got {type(tensor).__name__}")
    if tensor.ndim != ndim or (tail and tuple(tensor.shape[-len(tail) :]) != tail):
        raise ValueError(f"{name} must have shape {expected}, got {tuple(tensor.shape)}")


class BevEncoder(BevEncoderPreTrainedModel):
    """Sensors of a batch of agent frames -> BEV feature maps `[B, C, H, W]` on each agent's grid.

    camera branch (CNN per view + lift-splat, learned depth) ┐
                                                              ├ ConvFuser (concat, Conv3x3, BN, ReLU) -> residual blocks
    LiDAR branch (point MLP -> pillar max/mean -> convs)     ┘

    With `modality="camera"` or `"lidar"` only one branch exists and the fuser is a Conv3x3 + BN + ReLU on it.
    """

    def __init__(self, config: BevEncoderConfig) -> None:
        super().__init__(config)
        self.camera = CameraBranch(config) if config.uses_camera else None
        self.lidar = LidarBranch(config) if config.uses_lidar else None
        fused_in = (config.camera_channels if config.uses_camera else 0) + (
            config.lidar_channels if config.uses_lidar else 0
        )
        self.fuser = conv_bn_relu(fused_in, config.bev_channels)
        self.backbone = nn.Sequential(
            *[ResidualBlock(config.bev_channels) for _ in range(config.bev_backbone_layers)]
        )
        self.post_init()

    def _active_branches(self, modality: str | None) -> tuple[bool, bool]:
        if modality is None:
            return self.camera is not None, self.lidar is not None
        known = ("camera+lidar", "camera", "lidar")
        if modality not in known:
            raise ValueError(f"modality must be one of {known}, got {modality!r}")
        use_camera, use_lidar = "camera" in modality, "lidar" in modality
        if (use_camera and self.camera is None) or (use_lidar and self.lidar is None):
            raise ValueError(
                f"modality {modality!r} is not available: this encoder was built for {self.config.modality!r}"
            )
        return use_camera, use_lidar

    def _fuser_inputs(
        self, camera_bev: torch.Tensor | None, lidar_bev: torch.Tensor | None
    ) -> list[torch.Tensor]:
        """Branch maps in fuser order; a branch that exists but is switched off gives zeros."""
        reference = camera_bev if camera_bev is not None else lidar_bev
        parts = []
        for branch, bev, channels in (
            (self.camera, camera_bev, self.config.camera_channels),
            (self.lidar, lidar_bev, self.config.lidar_channels),
        ):
            if branch is not None:
                parts.append(
                    bev
                    if bev is not None
                    else reference.new_zeros(reference.shape[0], channels, *reference.shape[2:])
                )
        return parts

    def _validated_images(
        self, images: torch.Tensor | None, intrinsics: torch.Tensor | None, extrinsics: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        if images is None or intrinsics is None or extrinsics is None:
            raise ValueError(
                f"modality {self.config.modality!r} needs images [B, N_c, 3, H_img, W_img], intrinsics "
                "[B, N_c, 3, 3] and extrinsics [B, N_c, 4, 4]"
            )
        _check_shape("images", images, "[B, N_c, 3, H_img, W_img]", 5)
        if images.shape[2] != 3:
            raise ValueError(
                f"images must have shape [B, N_c, 3, H_img, W_img] (RGB), got {tuple(images.shape)}"
            )
        stride = self.config.camera_feature_stride
        if images.shape[3] % stride or images.shape[4] % stride:
            raise ValueError(
                f"images height and width must be divisible by {stride}, got {tuple(images.shape[3:])}"
            )
        _check_shape("intrinsics", intrinsics, "[B, N_c, 3, 3]", 4, (3, 3))
        _check_shape("extrinsics", extrinsics, "[B, N_c, 4, 4]", 4, (4, 4))
        if intrinsics.shape[:2] != images.shape[:2] or extrinsics.shape[:2] != images.shape[:2]:
            raise ValueError(
                f"images {tuple(images.shape[:2])}, intrinsics {tuple(intrinsics.shape[:2])} and extrinsics "
                f"{tuple(extrinsics.shape[:2])} must agree on [B, N_c]"
            )
        dtype = self.fuser[0].weight.dtype
        images = images.to(dtype) / 255.0 if images.dtype == torch.uint8 else images.to(dtype)
        # geometry stays in float32 at least: K^-1 and metres do not survive float16
        geo = torch.float64 if intrinsics.dtype == torch.float64 else torch.float32
        return images, intrinsics.to(geo), extrinsics.to(geo)

    def forward(
        self,
        images: torch.Tensor | None = None,
        intrinsics: torch.Tensor | None = None,
        extrinsics: torch.Tensor | None = None,
        lidar_points: torch.Tensor | None = None,
        lidar_mask: torch.Tensor | None = None,
        modality: str | None = None,
        return_dict: bool | None = None,
        **kwargs,
    ) -> BevEncoderOutput | tuple:
        """Encode a batch of agent frames.

        Args:
            images: `[B, N_c, 3, H_img, W_img]` RGB, float in `[0, 1]` or uint8 (camera modalities).
            intrinsics: `[B, N_c, 3, 3]` `K` per view in pixels (camera modalities).
            extrinsics: `[B, N_c, 4, 4]` `T_agent_camera`, OpenCV camera frame -> agent frame (camera modalities).
            lidar_points: `[B, N, 4]` `(x, y, z, intensity)` in the agent frame, padded (LiDAR modalities).
            lidar_mask: `[B, N]` bool, True for real points (default: all real).
            modality: sensors to use at this call, a subset of `config.modality` (default: all of them). A branch
                switched off contributes a zero map to the fuser (a sensor failure), and its inputs may be None.

        Returns:
            [`BevEncoderOutput`] with `bev_features [B, C, H, W]`.
        """
        use_camera, use_lidar = self._active_branches(modality)
        camera_bev = lidar_bev = None
        batch = None
        if use_camera:
            images, intrinsics, extrinsics = self._validated_images(images, intrinsics, extrinsics)
            camera_bev = self.camera(images, intrinsics, extrinsics)
            batch = images.shape[0]
        if use_lidar:
            if lidar_points is None:
                raise ValueError(f"modality {self.config.modality!r} needs lidar_points [B, N, 4]")
            _check_shape("lidar_points", lidar_points, "[B, N, 4] (x, y, z, intensity)", 3, (4,))
            if batch is not None and lidar_points.shape[0] != batch:
                raise ValueError(f"lidar_points has batch {lidar_points.shape[0]}, images have batch {batch}")
            if lidar_mask is not None and (
                lidar_mask.shape != lidar_points.shape[:2] or lidar_mask.dtype != torch.bool
            ):
                raise ValueError(
                    f"lidar_mask must be a bool tensor of shape [B, N] = {tuple(lidar_points.shape[:2])}, got "
                    f"{lidar_mask.dtype} {tuple(lidar_mask.shape)}"
                )
            lidar_bev = self.lidar(lidar_points.to(self.fuser[0].weight.dtype), lidar_mask)
        fused = self.fuser(torch.cat(self._fuser_inputs(camera_bev, lidar_bev), dim=1))
        bev = self.backbone(fused)
        output = BevEncoderOutput(bev_features=bev, camera_bev=camera_bev, lidar_bev=lidar_bev)
        use_dict = return_dict if return_dict is not None else self.config.return_dict
        return output if use_dict else output.to_tuple()


class BevEncoderForSemanticMap(BevEncoderPreTrainedModel):
    """[`BevEncoder`] + a small head predicting a BEV class map (background, building, car, large vehicle).

    Used to pre-train the encoder on the simulator's ground truth; the encoder alone is then frozen and saved.
    """

    def __init__(self, config: BevEncoderConfig) -> None:
        super().__init__(config)
        self.encoder = BevEncoder(config)
        self.head = nn.Sequential(
            conv_bn_relu(config.bev_channels, config.head_channels),
            nn.Conv2d(config.head_channels, config.num_semantic_classes, 1),
        )
        self.post_init()

    def forward(
        self,
        images: torch.Tensor | None = None,
        intrinsics: torch.Tensor | None = None,
        extrinsics: torch.Tensor | None = None,
        lidar_points: torch.Tensor | None = None,
        lidar_mask: torch.Tensor | None = None,
        labels: torch.Tensor | None = None,
        modality: str | None = None,
        return_dict: bool | None = None,
        **kwargs,
    ) -> BevSemanticMapOutput | tuple:
        """Class scores per BEV cell; `labels [B, H, W]` (int64 class index) adds the weighted cross-entropy."""
        bev = self.encoder(
            images,
            intrinsics,
            extrinsics,
            lidar_points,
            lidar_mask,
            modality=modality,
            return_dict=True,
        ).bev_features
        logits = self.head(bev)
        loss = None
        if labels is not None:
            if labels.shape != (logits.shape[0], *logits.shape[2:]):
                raise ValueError(
                    f"labels must have shape [B, H, W] = {(logits.shape[0], *logits.shape[2:])}, got {tuple(labels.shape)}"
                )
            loss = F.cross_entropy(logits, labels.long(), weight=logits.new_tensor(self.config.class_weights))
        output = BevSemanticMapOutput(loss=loss, logits=logits, bev_features=bev)
        use_dict = return_dict if return_dict is not None else self.config.return_dict
        return output if use_dict else output.to_tuple()


def load_frozen_encoder(path: str, device: str | torch.device = "cpu") -> BevEncoder:
    """Load a saved [`BevEncoder`] (a `save_pretrained` folder) in eval mode with gradients off."""
    encoder = BevEncoder.from_pretrained(path)
    return encoder.to(device).eval().requires_grad_(False)
