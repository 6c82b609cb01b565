"""Configuration of the BEV-injection connector."""

from __future__ import annotations

import dataclasses
import difflib
import functools
import inspect
import os
from typing import Any

from transformers import GenerationConfig, PretrainedConfig

TEMPORAL_WINDOWS = ("causal", "symmetric")
HELPER_FUSIONS = ("concat", "max")
MODALITIES = ("camera+lidar", "camera", "lidar")
FLOAT_FIELDS = ("bev_range_m", "target_embedding_std", "dropout", "initializer_range")
OPTIONAL_STRING_FIELDS = ("backbone_name_or_path", "system_prompt")
# Keys `attach()` and `BevInjectedModel.save_pretrained` record beside the fields: `name -> (types, expected form)`.
RECORDED_KEYS: dict[str, tuple[tuple[type, ...], str]] = {
    "placeholder_token": ((str, type(None)), "a string or null"),
    "placeholder_token_id": ((int, type(None)), "an integer or null"),
    "lora_adapter_subfolder": ((str, type(None)), "a string or null"),
}


@functools.cache
def _transformers_config_keys() -> frozenset[str]:
    """Keys that transformers' own `PretrainedConfig` writes or accepts in a `config.json`."""
    keys = {field.name for field in dataclasses.fields(PretrainedConfig)}
    keys |= set(PretrainedConfig().to_dict())
    # consumed by `PretrainedConfig.__post_init__` / `from_dict` (older transformers also wrote some of them)
    keys |= {
        "model_type", "torch_dtype", "name_or_path", "_name_or_path", "_commit_hash", "num_labels",
        "output_attentions", "attn_implementation", "experts_implementation", "per_layer_config",
        "_attn_implementation", "_attn_implementation_internal", "_experts_implementation",
        "_experts_implementation_internal", "_from_auto", "_from_pipeline",
    }  # fmt: skip
    keys |= set(GenerationConfig._get_default_generation_params())  # popped, with a warning, by transformers
    return frozenset(keys)


def _type_name(value: object) -> str:
    return type(value).__name__


def _as_float(name: str, value: Any) -> float:
    """`value` as a float; a `ValueError` naming the field for anything but a real number (a string, a bool)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(
            f"BevConnectorConfig.{name} must be a number (float), got {value!r} ({_type_name(value)})"
        )
    return float(value)


class BevConnectorConfig(PretrainedConfig):
    r"""Configuration of [`BevInjectionConnector`], the only trained part of a BEV-injected LLM.

    The connector reads per-agent BEV feature maps produced by a frozen BEV encoder, fuses them over time and
    across agents in the ego frame, distils them into a few instruction-aware tokens and projects those tokens to
    the hidden size of a frozen LLM. Every ablation and ego-only baseline of the paper is a configuration.

    Args:
        bev_channels (`int`, defaults to 32):
            Channels `C` of one agent's BEV feature map `[C, H, W]` (the frozen encoder's output).
        bev_height (`int`, defaults to 64):
            Rows `H` of the BEV map. Row 0 is the far front (`x = +bev_range_m`), see `bev_connector.geometry`.
        bev_width (`int`, defaults to 64):
            Columns `W` of the BEV map. Column 0 is the far left (`y = +bev_range_m`).
        bev_range_m (`float`, defaults to 64.0):
            Half extent of the square, agent-centred BEV grid in metres: it covers `x, y` in `[-r, r]`.
            The cell size is `2 * bev_range_m / bev_height` (2 m by default).
        num_frames (`int`, defaults to 3):
            Frames `T` in the temporal window (the paper uses three key frames).
        temporal_window (`str`, defaults to `"causal"`):
            `"causal"`: frames `t-T+1 .. t` (the last frame is the current one). `"symmetric"`: the paper's window
            `t-Δ .. t+Δ` with `T = 2Δ+1`; it uses future frames and therefore leaks the answer to blockage
            prediction. The current frame is the last one (causal) or the middle one (symmetric).
        max_agents (`int`, defaults to 6):
            Agents `A` per sample: the ego (index 0) and up to `A-1` helpers.
        aggregator_channels (`int`, defaults to 64):
            Output channels of the Conv3x3 that fuses the concatenated agent maps (BEVFusion's ConvFuser shape).
        bev_patch_size (`int`, defaults to 2):
            The aggregated map is cut into `p x p` patches before the Q-Former cross-attends to it, so the
            Q-Former sees `(H/p) * (W/p)` BEV tokens.
        temporal_num_heads (`int`, defaults to 4):
            Heads of the temporal self-attention; must divide `bev_channels`.
        num_query_tokens (`int`, defaults to 16):
            Learned queries `N_q` of the Q-Former: the number of BEV tokens `F_bev` injected into the LLM.
        qformer_hidden_size (`int`, defaults to 256):
            Hidden size of the Q-Former and of the ego cross-attention.
        qformer_num_hidden_layers (`int`, defaults to 2):
            Layers of the Q-Former.
        qformer_num_attention_heads (`int`, defaults to 4):
            Attention heads of the Q-Former and of the ego cross-attention.
        qformer_intermediate_size (`int`, defaults to 512):
            Feed-forward size of the Q-Former.
        qformer_cross_attention_frequency (`int`, defaults to 1):
            Every this many Q-Former layers cross-attend to the BEV tokens.
        max_instruction_tokens (`int`, defaults to 128):
            Length of the Q-Former's position table; a longer instruction is rejected with a `ValueError`.
        ego_token_grid (`int`, defaults to 4):
            The ego BEV map is pooled to a `g x g` grid: `g*g` ego tokens `F_ego`.
        llm_hidden_size (`int`, defaults to 4096):
            Hidden size of the frozen LLM the tokens are injected into (4096 for Llama-3.2-11B-Vision's text
            model). `attach()` sets it from the backbone.
        target_embedding_std (`float`, defaults to 0.02):
            Initial per-channel scale of the connector's output (a LayerNorm whose weight starts at this value), so
            that injected tokens start with the element scale of the frozen LLM's own input embeddings (the standard
            deviation of its embedding table; `attach()` can set it from the backbone). The scale is learned.
        backbone_name_or_path (`str`, *optional*):
            The backbone this connector was trained on, recorded for the model card and reloading.
        system_prompt (`str`, *optional*):
            The system message of the chat prompts the connector was trained with (`None`: the chat template's
            default). The training recipe records it; evaluation, `predict` and `bev-connector ask` use it unless
            given another, since a connector answers reliably only under the prompt it was trained on.
        use_temporal_fusion (`bool`, defaults to `True`):
            Temporal self-attention over the window. Off: only the current frame of each agent is used.
        use_multi_agent_warp (`bool`, defaults to `True`):
            Warp helper maps into the ego frame from the poses. Off: helper maps are concatenated in their own
            frames (the paper's "w/o multi-agent warp" ablation).
        use_helpers (`bool`, defaults to `True`):
            Use helper agents at all. Off: the ego-only baseline.
        helper_fusion (`str`, defaults to `"concat"`):
            How the warped helper maps enter the aggregator. `"concat"`: every helper slot brings its map and
            valid mask as its own channels (the paper's concat + Conv3x3; the aggregator's weights differ per
            slot). `"max"`: the element-wise maximum over the helpers that are present and cover the cell
            (F-Cooper's maxout fusion) plus one channel counting them: the same weights serve any number and
            order of helpers, and the aggregator has `C + 1` helper channels whatever `max_agents` is.
        use_qformer (`bool`, defaults to `True`):
            Instruction-aware Q-Former. Off: the aggregated map is pooled to `num_query_tokens` cells and
            projected (the paper's "w/o Q-Former" ablation); the instruction does not shape the BEV tokens.
        use_ego_cross_attention (`bool`, defaults to `True`):
            `F'_ego = F_ego + CrossAttn(F_ego, F_bev)`. Off: `F'_ego = F_ego`.
        use_link_geometry (`bool`, defaults to `False`):
            Draw the ego -> RSU segment on the ego grid (`bev_connector.link_geometry.link_maps`: 2 channels, from
            the ego's current pose and the RSU's world position) and fuse it with the agents' maps in the
            aggregator, so the connector knows which cells the link crosses, and inject one more token, `F_link`:
            the aggregated map sampled along that segment. The forward then needs `rsu_position [B, 3]`. The
            training recipe's configs turn it on.
        instruction_aware_link_token (`bool`, defaults to `False`):
            Modulate `F_link` by the instruction (FiLM from the mean of its LLM embeddings, zero-initialised).
            Off, `F_link` is the same whatever is asked, and the frozen LLM must learn from the question which part
            of it to read; on, the connector can put the asked task's answer along one direction. Needs
            `use_link_geometry`.
        use_readout_token (`bool`, defaults to `False`):
            Inject one more token, `F_read`, after the others: the connector's own logit for each of the
            `num_readout_tasks` tasks, read linearly from `[mean F'_ego; mean F_bev; F_link]`, squashed by tanh and
            embedded. The frozen LLM can then find the asked task's verdict in one token rather than spread over
            all of them. The training recipe's label probe trains these logits instead of a read-out of its own.
            Beyond the paper.
        num_readout_tasks (`int`, defaults to 3):
            Tasks the readout token carries a logit for, in the order of `task_index` (LoS, availability,
            blockage).
        readout_asked_task (`bool`, defaults to `False`):
            With `use_readout_token`: `F_read` embeds only the asked task's verdict, along one direction shared by
            every task. A linear task classifier on the mean and the channel-wise max of the instruction's LLM
            embeddings weighs the per-task verdicts (the training recipe's label probe trains it on the samples'
            task). The frozen LLM then reads the same direction whatever is asked, instead of having to pick a
            task's direction from the question. Needs the instruction at every call.
        readout_from_answers (`bool`, defaults to `False`):
            With `readout_asked_task`: start `F_read` at the frozen LLM's own input embeddings of the answer
            words, `w = (E[Yes] - E[No]) / 2` and `b = (E[Yes] + E[No]) / 2`, so a verdict of +1 is injected as the
            embedding of "Yes" and -1 as that of "No" (`attach()` reads them through the tokenizer; both stay
            trainable). Otherwise `w` and `b` start random, and the LM stage has to discover which direction of
            the token carries the verdict before the LLM can pass it on.
        modality (`str`, defaults to `"camera+lidar"`):
            Which sensors the frozen encoder used for the BEV features this connector reads: `"camera+lidar"`,
            `"camera"` or `"lidar"`. Recorded so that features and connector match.
        dropout (`float`, defaults to 0.0):
            Dropout in the connector's attention blocks.
        initializer_range (`float`, defaults to 0.02):
            Standard deviation of the normal initialisation of linear and embedding weights.
    """

    model_type = "bev_connector"

    def __init__(
        self,
        bev_channels: int = 32,
        bev_height: int = 64,
        bev_width: int = 64,
        bev_range_m: float = 64.0,
        num_frames: int = 3,
        temporal_window: str = "causal",
        max_agents: int = 6,
        aggregator_channels: int = 64,
        bev_patch_size: int = 2,
        temporal_num_heads: int = 4,
        num_query_tokens: int = 16,
        qformer_hidden_size: int = 256,
        qformer_num_hidden_layers: int = 2,
        qformer_num_attention_heads: int = 4,
        qformer_intermediate_size: int = 512,
        qformer_cross_attention_frequency: int = 1,
        max_instruction_tokens: int = 128,
        ego_token_grid: int = 4,
        llm_hidden_size: int = 4096,
        target_embedding_std: float = 0.02,
        backbone_name_or_path: str | None = None,
        system_prompt: str | None = None,
        use_temporal_fusion: bool = True,
        use_multi_agent_warp: bool = True,
        use_helpers: bool = True,
        helper_fusion: str = "concat",
        use_qformer: bool = True,
        use_ego_cross_attention: bool = True,
        use_link_geometry: bool = False,
        instruction_aware_link_token: bool = False,
        use_readout_token: bool = False,
        num_readout_tasks: int = 3,
        readout_asked_task: bool = False,
        readout_from_answers: bool = False,
        modality: str = "camera+lidar",
        dropout: float = 0.0,
        initializer_range: float = 0.02,
        **kwargs: Any,
    ) -> None:
        self._check_extra_keys(kwargs)
        self.bev_channels = bev_channels
        self.bev_height = bev_height
        self.bev_width = bev_width
        self.bev_range_m = _as_float("bev_range_m", bev_range_m)
        self.num_frames = num_frames
        self.temporal_window = temporal_window
        self.max_agents = max_agents
        self.aggregator_channels = aggregator_channels
        self.bev_patch_size = bev_patch_size
        self.temporal_num_heads = temporal_num_heads
        self.num_query_tokens = num_query_tokens
        self.qformer_hidden_size = qformer_hidden_size
        self.qformer_num_hidden_layers = qformer_num_hidden_layers
        self.qformer_num_attention_heads = qformer_num_attention_heads
        self.qformer_intermediate_size = qformer_intermediate_size
        self.qformer_cross_attention_frequency = qformer_cross_attention_frequency
        self.max_instruction_tokens = max_instruction_tokens
        self.ego_token_grid = ego_token_grid
        self.llm_hidden_size = llm_hidden_size
        self.target_embedding_std = _as_float("target_embedding_std", target_embedding_std)
        self.backbone_name_or_path = backbone_name_or_path
        self.system_prompt = system_prompt
        self.use_temporal_fusion = use_temporal_fusion
        self.use_multi_agent_warp = use_multi_agent_warp
        self.use_helpers = use_helpers
        self.helper_fusion = helper_fusion
        self.use_qformer = use_qformer
        self.use_ego_cross_attention = use_ego_cross_attention
        self.use_link_geometry = use_link_geometry
        self.instruction_aware_link_token = instruction_aware_link_token
        self.use_readout_token = use_readout_token
        self.num_readout_tasks = num_readout_tasks
        self.readout_asked_task = readout_asked_task
        self.readout_from_answers = readout_from_answers
        self.modality = modality
        self.dropout = _as_float("dropout", dropout)
        self.initializer_range = _as_float("initializer_range", initializer_range)
        super().__init__(**kwargs)
        self.validate()

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        """The connector's own fields (the arguments of `__init__`)."""
        return tuple(
            name for name in inspect.signature(cls.__init__).parameters if name not in ("self", "kwargs")
        )

    @classmethod
    def _check_extra_keys(cls, kwargs: dict[str, Any]) -> None:
        """Refuse a key that is neither a field, one of `RECORDED_KEYS`, nor transformers' own config key.

        A misspelt switch would otherwise be stored as an attribute nobody reads, and build another model.
        """
        known = set(cls.field_names()) | set(RECORDED_KEYS)
        unknown = [key for key in kwargs if key not in known and key not in _transformers_config_keys()]
        if unknown:
            hints = []
            for key in unknown:
                close = difflib.get_close_matches(key, sorted(known), n=1)
                hints.append(f"{key!r}" + (f" (did you mean {close[0]!r}?)" if close else ""))
            raise ValueError(f"BevConnectorConfig got unknown field(s): {', '.join(hints)}")
        for key, (types, form) in RECORDED_KEYS.items():
            value = kwargs.get(key)
            if isinstance(value, bool) or not isinstance(value, types):
                raise ValueError(
                    f"BevConnectorConfig.{key} must be {form}, got {value!r} ({_type_name(value)})"
                )

    @classmethod
    def from_pretrained(cls, pretrained_model_name_or_path: str | os.PathLike[str], **kwargs: Any):
        """`PretrainedConfig.from_pretrained`, with a bad `config.json` reported as a `ValueError` naming the
        file (or the Hub id) and the field."""
        try:
            return super().from_pretrained(pretrained_model_name_or_path, **kwargs)
        except ValueError as error:
            source = os.fspath(pretrained_model_name_or_path)
            if os.path.isdir(source):
                source = os.path.join(source, "config.json")
            raise ValueError(f"{source}: {error}") from error

    @property
    def bev_resolution_m(self) -> float:
        """Cell size of the BEV grid in metres."""
        return 2.0 * self.bev_range_m / self.bev_height

    @property
    def current_frame_index(self) -> int:
        """Index of frame `t` inside the window: the last (causal) or the middle one (symmetric)."""
        return self.num_frames - 1 if self.temporal_window == "causal" else self.num_frames // 2

    @property
    def num_injected_tokens(self) -> int:
        """Tokens the connector injects into the LLM: `g*g` ego tokens + `N_q` BEV tokens (+ 1 link token with
        `use_link_geometry`, + 1 readout token with `use_readout_token`)."""
        extra = int(self.use_link_geometry) + int(self.use_readout_token)
        return self.ego_token_grid**2 + self.num_query_tokens + extra

    def validate(self) -> None:
        """Raise a `ValueError` naming the first field whose value cannot work."""
        positive = [
            "bev_channels", "bev_height", "bev_width", "num_frames", "max_agents", "aggregator_channels",
            "bev_patch_size", "temporal_num_heads", "num_query_tokens", "qformer_hidden_size",
            "qformer_num_hidden_layers", "qformer_num_attention_heads", "qformer_intermediate_size",
            "qformer_cross_attention_frequency", "max_instruction_tokens", "ego_token_grid", "llm_hidden_size",
            "num_readout_tasks",
        ]  # fmt: skip
        for name in positive:
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise ValueError(
                    f"BevConnectorConfig.{name} must be a positive integer, got {value!r} ({_type_name(value)})"
                )
        switches = [
            "use_temporal_fusion", "use_multi_agent_warp", "use_helpers", "use_qformer", "use_ego_cross_attention",
            "use_link_geometry", "instruction_aware_link_token", "use_readout_token", "readout_asked_task",
        ]  # fmt: skip
        for name in switches:
            if not isinstance(getattr(self, name), bool):
                raise ValueError(
                    f"BevConnectorConfig.{name} must be True or False (bool), got {getattr(self, name)!r} "
                    f"({_type_name(getattr(self, name))})"
                )
        for name in OPTIONAL_STRING_FIELDS:
            value = getattr(self, name)
            if value is not None and not isinstance(value, str):
                raise ValueError(
                    f"BevConnectorConfig.{name} must be a string or None, got {value!r} ({_type_name(value)})"
                )
        for name in FLOAT_FIELDS:
            _as_float(name, getattr(self, name))  # also after an assignment to the attribute
        if self.instruction_aware_link_token and not self.use_link_geometry:
            raise ValueError(
                "BevConnectorConfig.instruction_aware_link_token=True needs use_link_geometry=True (it modulates "
                "the link token)"
            )
        if self.readout_asked_task and not self.use_readout_token:
            raise ValueError(
                "BevConnectorConfig.readout_asked_task=True needs use_readout_token=True (it selects what the "
                "readout token embeds)"
            )
        if self.readout_from_answers and not self.readout_asked_task:
            raise ValueError(
                "BevConnectorConfig.readout_from_answers=True needs readout_asked_task=True (one verdict along one "
                "direction, which the answer embeddings then span)"
            )
        if not self.bev_range_m > 0:
            raise ValueError(f"BevConnectorConfig.bev_range_m must be > 0 metres, got {self.bev_range_m!r}")
        if self.bev_height != self.bev_width:
            raise ValueError(
                f"BevConnectorConfig needs a square BEV grid: bev_height={self.bev_height}, bev_width={self.bev_width}"
            )
        if self.temporal_window not in TEMPORAL_WINDOWS:
            raise ValueError(
                f"BevConnectorConfig.temporal_window must be one of {TEMPORAL_WINDOWS}, got {self.temporal_window!r}"
            )
        if self.temporal_window == "symmetric" and self.num_frames % 2 == 0:
            raise ValueError(
                f"BevConnectorConfig.num_frames must be odd (2Δ+1) for the symmetric window, got {self.num_frames}"
            )
        if self.helper_fusion not in HELPER_FUSIONS:
            raise ValueError(
                f"BevConnectorConfig.helper_fusion must be one of {HELPER_FUSIONS}, got {self.helper_fusion!r}"
            )
        if self.modality not in MODALITIES:
            raise ValueError(
                f"BevConnectorConfig.modality must be one of {MODALITIES}, got {self.modality!r}"
            )
        if self.bev_channels % self.temporal_num_heads:
            raise ValueError(
                f"BevConnectorConfig.temporal_num_heads={self.temporal_num_heads} must divide "
                f"bev_channels={self.bev_channels}"
            )
        if self.qformer_hidden_size % self.qformer_num_attention_heads:
            raise ValueError(
                f"BevConnectorConfig.qformer_num_attention_heads={self.qformer_num_attention_heads} must divide "
                f"qformer_hidden_size={self.qformer_hidden_size}"
            )
        if self.bev_height % self.bev_patch_size:
            raise ValueError(
                f"BevConnectorConfig.bev_patch_size={self.bev_patch_size} must divide bev_height={self.bev_height}"
            )
        if not self.target_embedding_std > 0:
            raise ValueError(
                f"BevConnectorConfig.target_embedding_std must be > 0, got {self.target_embedding_std!r}"
            )
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"BevConnectorConfig.dropout must be in [0, 1), got {self.dropout!r}")
