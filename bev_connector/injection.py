"""`attach()`: give a frozen Hugging Face (M)LLM collaborative BEV perception through a trainable connector.

    >>> from bev_connector import attach
    >>> model = attach(llm, tokenizer=tokenizer, bev_channels=32, num_query_tokens=16)   # builds the connector
    >>> out = model(input_ids=..., attention_mask=..., labels=..., bev=..., poses=..., agent_mask=...)
    >>> out.loss.backward()                       # gradients reach the connector only
    >>> model.save_pretrained("my-connector")     # connector weights + config naming the backbone; no LLM weight
    >>> model = BevInjectedModel.from_pretrained("my-connector", backbone=llm, tokenizer=tokenizer)

`BevInjectedModel` is a plain `torch.nn.Module`, not a `PreTrainedModel`: transformers' save/load machinery
assumes a model owns (and saves, ties, re-initialises, dispatches) all of its weights, while here the backbone is
loaded by the user, stays frozen and must never be written. The connector itself *is* a `PreTrainedModel`
(registered with `AutoModel`), so a saved folder is an ordinary transformers model folder, and the wrapper's
`save_pretrained` / `from_pretrained` / `push_to_hub` are thin functions around it. `generate()`,
`activation_checkpointing_enable()` and `.config` are forwarded so the `Trainer` and `generate` work as usual.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn
from transformers import PreTrainedModel, PreTrainedTokenizerBase
from transformers.modeling_layers import GradientCheckpointingLayer
from transformers.modeling_outputs import CausalLMOutputWithPast

from .backbones import introspection as backbones
from .configuration_bev_connector import BevConnectorConfig
from .modeling_bev_connector import BevConnectorOutput, BevInjectionConnector, check_connector_source
from .prefix_cache import OpeningCache, SharedOpening, cache_argument, can_cache_opening, shared_opening
from .prompting import PLACEHOLDER_TOKEN, add_placeholder_token
from .sequence_assembly import AssembledInputs, assemble_inputs, select_instruction
from .tasks import IGNORE_INDEX

ADAPTER_SUBFOLDER = "adapter"  # where a LoRA adapter of the backbone is saved, beside the connector
# What a saved connector folder holds (the files fetched for a Hub id): never a backbone weight.
CONNECTOR_FILES = (
    "config.json",
    "*.safetensors",
    "*.safetensors.index.json",
    "README.md",
    f"{ADAPTER_SUBFOLDER}/*",
)


@dataclass
class BevInjectedOutput(CausalLMOutputWithPast):
    """`CausalLMOutputWithPast` of the backbone over the assembled sequence (`L_out` positions), plus:

    When labels are given, `logits` cover only the last `K` positions of the assembled sequence (`[B, K, V]`):
    from the one before the first labelled token to the end (see `BevInjectedModel.forward`); `labels` is cut to
    the same `K`, so `logits[:, i]` predicts `labels[:, i + 1]` either way. With a cached prompt opening
    (`BevInjectedModel.cache_prompt_opening`, `L_o` tokens), `L_out` counts the positions after it, and
    `attention_mask`, `injected_mask` and `logits` cover those.

    Args:
        attention_mask (`[B, L_out]`): attention mask of the assembled sequence.
        labels (`[B, L_out]`, or `[B, K]` aligned with `logits`): labels of the assembled sequence (`-100` on
            injected, instruction, prompt tokens).
        injected_mask (`[B, L_out]` bool): where the connector's tokens sit.
        connector_output (`BevConnectorOutput`): the connector's tokens before injection.
        probe_logits (`[B]`): the label probe's logits on those tokens; only during joint training, where
            `ConnectorTrainer` attaches a probe that runs inside the forward.
    """

    attention_mask: torch.LongTensor | None = None
    labels: torch.LongTensor | None = None
    injected_mask: torch.BoolTensor | None = None
    connector_output: BevConnectorOutput | None = None
    probe_logits: torch.FloatTensor | None = None


_CAUSAL_LM_FIELDS = {f.name for f in dataclasses.fields(CausalLMOutputWithPast)}


def logits_span(labels: torch.Tensor) -> int:
    """How many trailing positions of `labels` `[B, L]` the logits must cover for the loss: from the position
    before the earliest labelled token of any row to the end (`L` when nothing is labelled)."""
    labelled = (labels != IGNORE_INDEX).any(dim=0).nonzero()
    if labelled.numel() == 0:
        return labels.shape[1]
    return labels.shape[1] - max(int(labelled[0, 0]) - 1, 0)


class BevInjectedModel(nn.Module):
    """A frozen backbone LLM with a trainable `BevInjectionConnector` feeding it BEV tokens.

    Build it with `attach()` or `BevInjectedModel.from_pretrained()`. Attributes: `backbone` (the frozen model,
    possibly a `peft.PeftModel` with a LoRA adapter), `connector`, `config` (the connector's config).

    Layouts (chosen per batch from `input_ids`):
      - placeholder: `input_ids` hold the placeholder token (`config.placeholder_token`, default `<bev>`) exactly
        `N_inj = config.num_injected_tokens` times per row (see `bev_connector.prompting.format_prompt`); those
        positions are overwritten with `[F'_ego; F_bev]` (`masked_scatter`, as InstructBLIP does).
      - prefix (no placeholder in `input_ids`): `[instruction_input_ids; F'_ego; F_bev; input_ids]`, the paper's
        layout; `input_ids` then hold what follows (`encode_examples`: an answer cue, and the answer when
        training; `None` is allowed).

    Either way `input_ids` keep their order at the end of the assembled sequence: text position `p` is output
    position `p + L_out - L` of the logits.

    The Q-Former reads `instruction_input_ids` (through the backbone's own input embeddings, no grad) if given;
    otherwise the prompt tokens of `input_ids`: attended, not placeholders, and label `-100` when labels are
    given (so training and generation read the same prompt), at most the last `max_instruction_tokens`.

    In the placeholder layout the prompt opening that every row of a batch shares (a chat template's system turn
    and user header) runs through the frozen backbone once, and later batches reuse its keys and values
    (`bev_connector.prefix_cache`); the output's logits, labels and masks then cover the positions after it.
    `cache_prompt_opening = False` turns that off; `opening_cache.clear()` forgets the memo (needed only after
    changing the backbone's weights in place).
    """

    main_input_name = "input_ids"  # what the Trainer reads to count tokens

    def __init__(self, backbone: nn.Module, connector: BevInjectionConnector) -> None:
        super().__init__()
        backbones.check_backbone(backbone)
        _check_hidden_size(connector.config, backbones.language_hidden_size(backbone))
        self.backbone = backbone
        self.connector = connector
        self._activation_checkpointing = False
        self.cache_prompt_opening = True
        self.opening_cache = OpeningCache()
        self._takes_logits_to_keep = backbones.takes_logits_to_keep(backbone)
        backbones.make_lm_head_input_contiguous(backbone)
        if not backbones.is_peft_model(backbone):
            backbones.freeze(backbone)
        backbone.eval()

    # ------------------------------------------------------------------------------------------ properties
    @property
    def config(self) -> BevConnectorConfig:
        """The connector's config (also records the backbone and the placeholder token)."""
        return self.connector.config

    @property
    def placeholder_token_id(self) -> int | None:
        """Id of the placeholder token in `input_ids`, or `None` if only the prefix layout is available."""
        return getattr(self.config, "placeholder_token_id", None)

    @property
    def device(self) -> torch.device:
        """Device of the backbone's input embeddings (where `input_ids` go)."""
        return backbones.base_model_of(self.backbone).get_input_embeddings().weight.device

    def num_parameters(self, only_trainable: bool = False, exclude_embeddings: bool = False) -> int:
        """Parameters of the whole model (backbone included), or only those that require grad; with
        `exclude_embeddings`, without the weights of embedding tables (the signature of `PreTrainedModel`'s,
        which the `Trainer` calls to count FLOPs)."""
        skipped = set()
        if exclude_embeddings:
            skipped = {id(p) for m in self.modules() if isinstance(m, nn.Embedding) for p in m.parameters()}
        return sum(
            p.numel()
            for p in self.parameters()
            if (p.requires_grad or not only_trainable) and id(p) not in skipped
        )

    # ------------------------------------------------------------------------------- modes / checkpointing
    def train(self, mode: bool = True) -> BevInjectedModel:
        """Set the connector's mode; the frozen backbone always stays in eval mode (no dropout).

        With activation checkpointing on, only the backbone's checkpointed layer blocks get `training=mode`
        (transformers checkpoints a layer only when it is in training mode); their dropout modules stay in eval.
        """
        super().train(mode)
        self.backbone.eval()
        if self._activation_checkpointing:
            for module in self.backbone.modules():
                if isinstance(module, GradientCheckpointingLayer):
                    module.training = mode
        return self

    def activation_checkpointing_enable(
        self, activation_checkpointing_kwargs: dict[str, Any] | None = None, **kwargs: Any
    ) -> None:
        """Turn on activation checkpointing in the backbone (what `Trainer(activation_checkpointing=True)` calls)."""
        base = backbones.base_model_of(self.backbone)
        if hasattr(base, "activation_checkpointing_enable"):
            base.activation_checkpointing_enable(
                activation_checkpointing_kwargs=activation_checkpointing_kwargs, **kwargs
            )
        else:  # transformers releases before the rename
            base.gradient_checkpointing_enable(
                gradient_checkpointing_kwargs=activation_checkpointing_kwargs, **kwargs
            )
        self._activation_checkpointing = True
        self.train(self.training)

    def gradient_checkpointing_enable(
        self, gradient_checkpointing_kwargs: dict[str, Any] | None = None, **kwargs: Any
    ):
        """Alias of `activation_checkpointing_enable` (the name transformers < 5.x used)."""
        self.activation_checkpointing_enable(gradient_checkpointing_kwargs, **kwargs)

    def activation_checkpointing_disable(self) -> None:
        """Turn activation checkpointing off again."""
        base = backbones.base_model_of(self.backbone)
        disable = (
            getattr(base, "activation_checkpointing_disable", None) or base.gradient_checkpointing_disable
        )
        disable()
        self._activation_checkpointing = False
        self.train(self.training)

    gradient_checkpointing_disable = activation_checkpointing_disable

    @property
    def is_gradient_checkpointing(self) -> bool:
        """Whether activation checkpointing is on."""
        return self._activation_checkpointing

    # ------------------------------------------------------------------------------------------ assembly
    def embed(self, input_ids: torch.LongTensor) -> torch.Tensor:
        """The backbone's input embeddings of `input_ids [B, S]` -> `[B, S, D]`; placeholders embed as id 0.

        The placeholder id may lie outside the embedding table (it is an added token): it is swapped for 0
        before the lookup and its embedding is overwritten by the injection anyway.
        """
        if self.placeholder_token_id is not None:
            input_ids = input_ids.masked_fill(input_ids == self.placeholder_token_id, 0)
        return backbones.embed_tokens(self.backbone, input_ids)

    def _instruction_for_qformer(
        self,
        input_ids: torch.LongTensor | None,
        attention_mask: torch.Tensor | None,
        placeholder_mask: torch.BoolTensor | None,
        instruction_input_ids: torch.LongTensor | None,
        instruction_attention_mask: torch.Tensor | None,
        labels: torch.Tensor | None,
    ) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """`(instruction_embeds [B, L, D], instruction_mask [B, L])` for the connector (no grad), or `(None, None)`."""
        if instruction_input_ids is not None:
            ids = instruction_input_ids
            mask = (
                instruction_attention_mask if instruction_attention_mask is not None else torch.ones_like(ids)
            )
        elif input_ids is not None and input_ids.shape[1] > 0:
            selected = select_instruction(
                input_ids, attention_mask, placeholder_mask, labels, self.config.max_instruction_tokens
            )
            if selected is None:
                return None, None
            ids, mask = selected
        else:
            return None, None
        with torch.no_grad():
            embeds = self.embed(ids)
        return embeds, mask

    def connector_outputs(
        self,
        bev: torch.Tensor,
        poses: torch.Tensor,
        agent_mask: torch.Tensor,
        instruction_input_ids: torch.LongTensor | None = None,
        instruction_attention_mask: torch.Tensor | None = None,
        rsu_position: torch.Tensor | None = None,
    ) -> BevConnectorOutput:
        """The connector alone, without the backbone: its tokens, and its readout logits where it has them.

        Args:
            bev, poses, agent_mask: `[B, A, T, C, H, W]`, `[B, A, T, 6]`, `[B, A]` (see `BevInjectionConnector`).
            instruction_input_ids, instruction_attention_mask: `[B, L]` the instruction, which the Q-Former (and
                an asked-task readout) reads through the backbone's embeddings.
            rsu_position: `[B, 3]` (a connector with `use_link_geometry` needs it).
        """
        for name, value in (("bev", bev), ("poses", poses), ("agent_mask", agent_mask)):
            _require_tensor(name, value)
        device = self.device
        if instruction_input_ids is not None:
            instruction_input_ids = instruction_input_ids.to(device)
            if instruction_attention_mask is not None:
                instruction_attention_mask = instruction_attention_mask.to(device)
        embeds, mask = self._instruction_for_qformer(
            None, None, None, instruction_input_ids, instruction_attention_mask, None
        )
        return self._run_connector(bev, poses, agent_mask, embeds, mask, rsu_position)

    def _run_connector(
        self,
        bev: torch.Tensor,
        poses: torch.Tensor,
        agent_mask: torch.Tensor,
        instruction_embeds: torch.Tensor | None,
        instruction_mask: torch.Tensor | None,
        rsu_position: torch.Tensor | None,
    ) -> BevConnectorOutput:
        device = self.connector.device
        move = lambda value: None if value is None else value.to(device)  # noqa: E731
        return self.connector(
            bev=bev.to(device), poses=poses.to(device), agent_mask=agent_mask.to(device),
            instruction_embeds=move(instruction_embeds), instruction_mask=move(instruction_mask),
            rsu_position=move(rsu_position),
        )  # fmt: skip

    def build_inputs(
        self,
        input_ids: torch.LongTensor | None,
        attention_mask: torch.Tensor | None,
        bev: torch.Tensor,
        poses: torch.Tensor,
        agent_mask: torch.Tensor,
        instruction_input_ids: torch.LongTensor | None = None,
        instruction_attention_mask: torch.Tensor | None = None,
        labels: torch.LongTensor | None = None,
        token_aligned: dict[str, torch.Tensor] | None = None,
        rsu_position: torch.Tensor | None = None,
    ) -> tuple[AssembledInputs, BevConnectorOutput]:
        """Run the connector and assemble the backbone's `inputs_embeds`, masks, positions and labels.

        Args:
            input_ids: `[B, S]` prompt (+ answer) ids, or `None` (prefix layout, nothing after the tokens).
            attention_mask: `[B, S]`; all ones when `None`.
            bev, poses, agent_mask: `[B, A, T, C, H, W]`, `[B, A, T, 6]`, `[B, A]` (see `BevInjectionConnector`).
            instruction_input_ids, instruction_attention_mask: `[B, L]` the instruction (tokenised for the backbone).
            labels: `[B, S]` aligned with `input_ids` (`-100` where no loss is taken).
            token_aligned: extra backbone inputs whose dim 1 runs over `input_ids` (Mllama's `cross_attention_mask`).
            rsu_position: `[B, 3]` the RSU antenna's world position (for a connector with `use_link_geometry`).
        """
        # Checked before anything runs, so a mistake is named here rather than deep inside torch.
        for name, value in (
            ("bev", bev), ("poses", poses), ("agent_mask", agent_mask), ("input_ids", input_ids),
            ("attention_mask", attention_mask), ("labels", labels), ("instruction_input_ids", instruction_input_ids),
            ("instruction_attention_mask", instruction_attention_mask), ("rsu_position", rsu_position),
        ):  # fmt: skip
            if value is not None or name in ("bev", "poses", "agent_mask"):
                _require_tensor(name, value)
        if bev.ndim != 6:
            raise ValueError(f"bev must be a tensor of shape {_INPUT_FORMS['bev']}, got {list(bev.shape)}")
        batch = bev.shape[0]
        if batch == 0:
            raise ValueError(
                f"empty batch: bev {list(bev.shape)} has no sample (B=0); pass at least one sample"
            )
        device = self.device
        if input_ids is None:
            input_ids = torch.zeros(batch, 0, dtype=torch.long, device=device)
            if labels is not None:
                raise ValueError(
                    "labels were given without input_ids: labels must be aligned with input_ids [B, S]"
                )
        if input_ids.ndim != 2:
            raise ValueError(f"input_ids must have shape [B, S], got {list(input_ids.shape)}")
        if input_ids.shape[0] != batch:
            raise ValueError(f"input_ids has batch {input_ids.shape[0]}, bev has {batch}")
        input_ids = input_ids.to(device)
        if attention_mask is None:
            attention_mask = torch.ones_like(input_ids)
        elif attention_mask.shape != input_ids.shape:
            raise ValueError(
                f"attention_mask must have the shape of input_ids {list(input_ids.shape)}, got {list(attention_mask.shape)}"
            )
        attention_mask = attention_mask.to(device)
        if labels is not None:
            if labels.shape != input_ids.shape:
                raise ValueError(
                    f"labels must have the shape of input_ids {list(input_ids.shape)}, got {list(labels.shape)}"
                )
            labels = labels.to(device)
        placeholder_mask = None
        if self.placeholder_token_id is not None:
            placeholder_mask = input_ids == self.placeholder_token_id
        splice = placeholder_mask is not None and bool(placeholder_mask.any())
        if instruction_input_ids is not None:
            instruction_input_ids = instruction_input_ids.to(device)
            if instruction_input_ids.ndim != 2 or instruction_input_ids.shape[0] != input_ids.shape[0]:
                raise ValueError(
                    f"instruction_input_ids must have shape [B={input_ids.shape[0]}, L], "
                    f"got {list(instruction_input_ids.shape)}"
                )
            if instruction_attention_mask is None:
                instruction_attention_mask = torch.ones_like(instruction_input_ids)
            elif instruction_attention_mask.shape != instruction_input_ids.shape:
                raise ValueError(
                    f"instruction_attention_mask must have the shape of instruction_input_ids "
                    f"{list(instruction_input_ids.shape)}, got {list(instruction_attention_mask.shape)}"
                )
            instruction_attention_mask = instruction_attention_mask.to(device)
        elif instruction_attention_mask is not None:
            raise ValueError("instruction_attention_mask was given without instruction_input_ids")
        labelled = None if labels is None else _labelled_positions(labels, attention_mask, placeholder_mask)
        self._check_token_ids(input_ids, instruction_input_ids, labels, labelled)
        self._check_sequence_length(
            attention_mask,
            None if splice else instruction_attention_mask,
            0 if splice else self.config.num_injected_tokens,
        )

        instruction_embeds, instruction_mask = self._instruction_for_qformer(
            input_ids,
            attention_mask,
            placeholder_mask,
            instruction_input_ids,
            instruction_attention_mask,
            labels,
        )
        connector_output = self._run_connector(
            bev, poses, agent_mask, instruction_embeds, instruction_mask, rsu_position
        )
        injected = connector_output.inputs_embeds.to(device)
        prefix_embeds = prefix_mask = None
        if not splice and instruction_input_ids is not None:
            prefix_embeds = instruction_embeds  # the instruction precedes the tokens (paper's layout)
            prefix_mask = instruction_attention_mask
        assembled = assemble_inputs(
            token_embeds=self.embed(input_ids),
            attention_mask=attention_mask,
            injected=injected,
            injected_attention=connector_output.attention_mask.to(device),
            placeholder_mask=placeholder_mask if splice else None,
            prefix_embeds=prefix_embeds,
            prefix_mask=prefix_mask,
            labels=labels,
            token_aligned={k: v.to(device) for k, v in (token_aligned or {}).items()},
        )
        return assembled, connector_output

    def _check_token_ids(
        self,
        input_ids: torch.LongTensor,
        instruction_input_ids: torch.LongTensor | None,
        labels: torch.LongTensor | None,
        labelled: torch.BoolTensor | None,
    ) -> None:
        """Raise a `ValueError` naming the argument when a token id cannot be looked up in the backbone's
        vocabulary (the placeholder id, which is never looked up, excepted) or a label where the loss is taken
        (`labelled [B, S]`) is not a token id."""
        rows = backbones.embedding_table_rows(self.backbone)
        for name, ids in (("input_ids", input_ids), ("instruction_input_ids", instruction_input_ids)):
            if ids is None or ids.numel() == 0:
                continue
            if ids.is_floating_point() or ids.dtype == torch.bool:
                raise ValueError(f"{name} must hold integer token ids, got dtype {ids.dtype}")
            looked_up = ids if self.placeholder_token_id is None else ids[ids != self.placeholder_token_id]
            if looked_up.numel() and (int(looked_up.min()) < 0 or int(looked_up.max()) >= rows):
                raise ValueError(
                    f"{name} holds token ids outside the backbone's vocabulary [0, {rows}): min "
                    f"{int(looked_up.min())}, max {int(looked_up.max())} (a tokenizer of another model?)"
                )
        if labels is not None and labelled is not None:
            head = (
                self.backbone.get_output_embeddings()
                if hasattr(self.backbone, "get_output_embeddings")
                else None
            )
            vocab = int(getattr(head, "out_features", 0) or rows)
            targets = labels[labelled]
            if targets.numel() and (int(targets.min()) < 0 or int(targets.max()) >= vocab):
                raise ValueError(
                    f"labels must be token ids in [0, {vocab}) or {IGNORE_INDEX} (no loss), got min "
                    f"{int(targets.min())}, max {int(targets.max())}"
                )

    def _check_sequence_length(
        self, attention_mask: torch.Tensor, prefix_mask: torch.Tensor | None, num_inserted: int
    ) -> None:
        """Raise a `ValueError` when the assembled sequence would need more positions than the backbone has
        (GPT-2 then fails deep in torch; a RoPE model such as Llama would run, silently, beyond its training)."""
        limit = getattr(backbones.text_config_of(self.backbone), "max_position_embeddings", None)
        if not isinstance(limit, int):
            return
        # position ids count attended tokens only (sequence_assembly.with_positions)
        text = attention_mask.long().sum(dim=1)
        prefix = prefix_mask.long().sum(dim=1) if prefix_mask is not None else torch.zeros_like(text)
        needed = int((text + prefix).max()) + num_inserted if text.numel() else num_inserted
        if needed > limit:
            raise ValueError(
                f"the assembled sequence needs {needed} positions (input_ids {int(text.max())}, instruction "
                f"prefix {int(prefix.max())}, injected tokens {num_inserted}), more than the backbone's "
                f"max_position_embeddings={limit}: shorten the prompt"
            )

    # ------------------------------------------------------------------------------------------ forward
    def forward(
        self,
        input_ids: torch.LongTensor | None = None,
        attention_mask: torch.Tensor | None = None,
        bev: torch.Tensor | None = None,
        poses: torch.Tensor | None = None,
        agent_mask: torch.Tensor | None = None,
        instruction_input_ids: torch.LongTensor | None = None,
        instruction_attention_mask: torch.Tensor | None = None,
        labels: torch.LongTensor | None = None,
        rsu_position: torch.Tensor | None = None,
        **backbone_kwargs: Any,
    ) -> BevInjectedOutput:
        """Inject the connector's tokens and run the frozen backbone.

        Args:
            input_ids, attention_mask, labels: `[B, S]` (see the class docstring for the two layouts).
            bev: `[B, A, T, C, H, W]`; poses: `[B, A, T, 6]`; agent_mask: `[B, A]` bool.
            instruction_input_ids, instruction_attention_mask: `[B, L]`, optional.
            rsu_position: `[B, 3]` the RSU antenna's world position; needed by a connector with
                `use_link_geometry`.
            **backbone_kwargs: passed to the backbone, e.g. a VLM's own image inputs (Mllama: `pixel_values`,
                `aspect_ratio_ids`, `aspect_ratio_mask`, `cross_attention_mask` aligned with `input_ids`;
                Llava: `pixel_values`), `logits_to_keep`, or the Trainer's `num_items_in_batch`.

        Returns:
            `BevInjectedOutput`: the backbone's loss and logits `[B, L_out, V]` over the assembled sequence, with
            its attention mask, labels and the injected-token mask.
        """
        if bev is None or poses is None or agent_mask is None:
            raise ValueError(
                "BevInjectedModel.forward needs bev [B, A, T, C, H, W], poses [B, A, T, 6], agent_mask [B, A]"
            )
        token_aligned = {
            k: backbone_kwargs.pop(k)
            for k in backbones.TOKEN_ALIGNED_KWARGS
            if backbone_kwargs.get(k) is not None
        }
        assembled, connector_output = self.build_inputs(
            input_ids,
            attention_mask,
            bev,
            poses,
            agent_mask,
            instruction_input_ids,
            instruction_attention_mask,
            labels,
            token_aligned,
            rsu_position=rsu_position,
        )
        inputs_embeds, positions = assembled.inputs_embeds, assembled.position_ids
        attention, labels, injected_mask = assembled.attention_mask, assembled.labels, assembled.injected_mask
        opening = self._cacheable_opening(input_ids, assembled, backbone_kwargs)
        if opening is not None:
            # The frozen opening's keys and values from the memo; the backbone runs on the rest of each row only.
            rest = opening.rest_columns(inputs_embeds.shape[1])
            backbone_kwargs[cache_argument(self.backbone)] = self.opening_cache.past_key_values(
                self.backbone, self.embed(opening.tokens[None].to(self.device))[0], opening.tokens, len(rest)
            )
            inputs_embeds = inputs_embeds.gather(1, rest[..., None].expand(-1, -1, inputs_embeds.shape[-1]))
            attention, positions = attention.gather(1, rest), positions.gather(1, rest)
            injected_mask = injected_mask.gather(1, rest)
            labels = None if labels is None else labels.gather(1, rest)
            # the backbone's mask spans the cached opening too
            backbone_kwargs["attention_mask"] = torch.cat(
                [attention.new_ones(len(rest), opening.length), attention], 1
            )
        if labels is not None and "logits_to_keep" not in backbone_kwargs and self._takes_logits_to_keep:
            # Answers sit at the end of every row, so the vocabulary projection (a fifth of SmolLM2's FLOPs)
            # and its backward run on the answer span only; the loss is unchanged.
            keep = logits_span(labels)
            backbone_kwargs["logits_to_keep"] = keep
            labels = labels[:, -keep:]
        backbone_kwargs.setdefault("attention_mask", attention)
        outputs = self.backbone(
            inputs_embeds=inputs_embeds,
            position_ids=positions,
            labels=labels,
            **assembled.token_aligned,
            **backbone_kwargs,
        )
        # Keep the backbone's own output fields (loss, logits, cache, ...) that a causal-LM output has.
        shared = {k: v for k, v in outputs.items() if k in _CAUSAL_LM_FIELDS}
        if opening is not None:
            for name in ("cache", "past_key_values"):  # the opening's memo, expanded: of no use to a caller
                shared.pop(name, None)
        return BevInjectedOutput(
            **shared,
            attention_mask=attention,
            labels=labels,
            injected_mask=injected_mask,
            connector_output=connector_output,
        )

    def _cacheable_opening(
        self, input_ids: torch.LongTensor | None, assembled: AssembledInputs, backbone_kwargs: dict[str, Any]
    ) -> SharedOpening | None:
        """The batch's shared prompt opening where its cached keys and values are exact (`bev_connector.prefix_cache`).

        Placeholder layout only: there the assembled sequence has the columns of `input_ids`."""
        if not self.cache_prompt_opening or input_ids is None or assembled.token_aligned:
            return None
        if input_ids.shape != assembled.attention_mask.shape or not bool(assembled.injected_mask.any()):
            return None
        if not can_cache_opening(self.backbone, self._activation_checkpointing, set(backbone_kwargs)):
            return None
        return shared_opening(
            input_ids.to(self.device), assembled.attention_mask, assembled.labels, assembled.injected_mask
        )

    @torch.no_grad()
    def generate(
        self,
        input_ids: torch.LongTensor | None = None,
        attention_mask: torch.Tensor | None = None,
        bev: torch.Tensor | None = None,
        poses: torch.Tensor | None = None,
        agent_mask: torch.Tensor | None = None,
        instruction_input_ids: torch.LongTensor | None = None,
        instruction_attention_mask: torch.Tensor | None = None,
        rsu_position: torch.Tensor | None = None,
        **generate_kwargs: Any,
    ) -> torch.LongTensor:
        """Generate an answer through the backbone's `generate()` from the assembled `inputs_embeds`.

        Takes the inputs of `forward` (without labels) plus any `generate` keyword (`max_new_tokens`,
        `do_sample`, a `GenerationConfig`, a VLM's image inputs, ...). `input_ids` must be left-padded (the last
        position of every row attended). Returns the new tokens only, `[B, num_new_tokens]` (transformers'
        behaviour for `inputs_embeds`): decode them with `tokenizer.batch_decode(..., skip_special_tokens=True)`.
        """
        if bev is None or poses is None or agent_mask is None:
            raise ValueError("BevInjectedModel.generate needs bev, poses and agent_mask")
        token_aligned = {
            k: generate_kwargs.pop(k)
            for k in backbones.TOKEN_ALIGNED_KWARGS
            if generate_kwargs.get(k) is not None
        }
        if (
            attention_mask is not None
            and attention_mask.shape[1] > 0
            and not bool(attention_mask[:, -1].all())
        ):
            raise ValueError(
                "generate() needs left-padded input_ids: attention_mask[:, -1] must be 1 for every row "
                "(tokenizer.padding_side = 'left')"
            )
        assembled, _ = self.build_inputs(
            input_ids,
            attention_mask,
            bev,
            poses,
            agent_mask,
            instruction_input_ids,
            instruction_attention_mask,
            None,
            token_aligned,
            rsu_position=rsu_position,
        )
        return self.backbone.generate(
            inputs_embeds=assembled.inputs_embeds,
            attention_mask=assembled.attention_mask,
            position_ids=assembled.position_ids,
            **assembled.token_aligned,
            **generate_kwargs,
        )

    # ------------------------------------------------------------------------------------- save / load
    def save_pretrained(
        self,
        save_directory: str | os.PathLike[str],
        *,
        model_card: bool = False,
        model_card_kwargs: dict[str, Any] | None = None,
        **kwargs: Any,
    ) -> None:
        """Write the connector only: `config.json` (naming the backbone) + `model.safetensors`.

        A LoRA adapter of the backbone (PEFT) goes to `save_directory/adapter/` (PEFT's own format). No weight
        of the frozen backbone is written. With `model_card`, also a `README.md` card rendered by
        `bev_connector.hub.write_model_card(**model_card_kwargs)` (what `push_to_hub` uploads). `kwargs` go to
        the connector's `save_pretrained`.
        """
        os.makedirs(save_directory, exist_ok=True)
        has_adapter = backbones.is_peft_model(self.backbone)
        self.config.lora_adapter_subfolder = ADAPTER_SUBFOLDER if has_adapter else None
        if self.config.backbone_name_or_path is None:
            self.config.backbone_name_or_path = backbones.backbone_name(self.backbone)
        self.connector.save_pretrained(save_directory, **kwargs)
        if has_adapter:
            # The embedding table is never resized (see prompting.py), so PEFT need not check for it (a Hub look-up).
            self.backbone.save_pretrained(
                os.path.join(save_directory, ADAPTER_SUBFOLDER), save_embedding_layers=False
            )
        if model_card:
            from .hub import write_model_card

            card_kwargs = {
                "num_parameters": self.num_parameters(only_trainable=True),
                **(model_card_kwargs or {}),
            }
            write_model_card(save_directory, self.config, **card_kwargs)

    @classmethod
    def from_pretrained(
        cls,
        pretrained_model_name_or_path: str | os.PathLike[str],
        backbone: PreTrainedModel,
        tokenizer: PreTrainedTokenizerBase | None = None,
        *,
        is_trainable: bool = False,
        revision: str | None = None,
        cache_dir: str | os.PathLike[str] | None = None,
        token: str | bool | None = None,
        local_files_only: bool = False,
    ) -> BevInjectedModel:
        """Restore a saved connector (local folder or Hub id) onto `backbone`.

        Args:
            pretrained_model_name_or_path: a folder written by `save_pretrained`, or a Hub repo id. A Hub id is
                resolved to a local snapshot of the connector files (`resolve_connector_folder`), then both are
                loaded by the same code.
            backbone: the frozen LLM, loaded by the caller; its hidden size must match the connector's.
            tokenizer: if given, the placeholder token is added to it and its id recorded.
            is_trainable: keep the connector (and a LoRA adapter) trainable; otherwise everything is frozen and
                the model is in eval mode (inference).
            revision, cache_dir, token, local_files_only: for the Hub download (`huggingface_hub.snapshot_download`).
        """
        folder = resolve_connector_folder(
            pretrained_model_name_or_path,
            revision=revision,
            cache_dir=cache_dir,
            token=token,
            local_files_only=local_files_only,
        )
        config = BevConnectorConfig.from_pretrained(folder)
        _check_hidden_size(
            config, backbones.language_hidden_size(backbone), str(pretrained_model_name_or_path)
        )
        connector = BevInjectionConnector.from_pretrained(folder, config=config)
        subfolder = getattr(config, "lora_adapter_subfolder", None)
        if subfolder:
            from peft import PeftModel

            backbones.freeze(backbone)
            backbone = PeftModel.from_pretrained(
                backbone, os.path.join(folder, subfolder), is_trainable=is_trainable
            )
        model = attach(backbone, connector=connector, tokenizer=tokenizer)
        connector.requires_grad_(is_trainable)
        return model.train(False) if not is_trainable else model

    def push_to_hub(
        self,
        repo_id: str,
        *,
        private: bool | None = None,
        token: str | None = None,
        revision: str | None = None,
        commit_message: str = "Upload BEV-injection connector",
        model_card_kwargs: dict[str, Any] | None = None,
    ) -> Any:
        """Upload the connector (and a LoRA adapter, if any) to the Hub; the backbone is never uploaded.

        The uploaded folder is exactly what `save_pretrained(folder, model_card=True)` writes: the connector, a
        LoRA adapter if any, and the model card. Returns the `huggingface_hub.CommitInfo`.
        """
        from huggingface_hub import HfApi

        with tempfile.TemporaryDirectory() as folder:
            card_kwargs = {"repo_id_or_path": repo_id, **(model_card_kwargs or {})}
            self.save_pretrained(folder, model_card=True, model_card_kwargs=card_kwargs)
            api = HfApi(token=token)
            api.create_repo(repo_id, private=private, exist_ok=True, repo_type="model")
            return api.upload_folder(
                repo_id=repo_id, folder_path=folder, commit_message=commit_message, revision=revision
            )


def resolve_connector_folder(
    path_or_repo_id: str | os.PathLike[str],
    *,
    revision: str | None = None,
    cache_dir: str | os.PathLike[str] | None = None,
    token: str | bool | None = None,
    local_files_only: bool = False,
) -> str:
    """A local folder holding a saved connector: `path_or_repo_id` itself if it is a folder, else a snapshot of
    the Hub repo `path_or_repo_id` with the connector's files only (config, safetensors, adapter, card).

    Raises a `ValueError` when it is neither a folder nor a repo that can be fetched (e.g. offline and not cached);
    at once, with no Hub request, for a local-looking path that does not exist (`./x`, `/x`, `~/x`, `a/b/c`).
    """
    path = check_connector_source(path_or_repo_id)
    if os.path.isdir(path):
        return path
    from huggingface_hub import snapshot_download

    try:
        return snapshot_download(
            repo_id=path,
            revision=revision,
            cache_dir=cache_dir,
            token=token,
            local_files_only=local_files_only,
            allow_patterns=list(CONNECTOR_FILES),
        )
    except Exception as error:  # invalid id, offline, missing repo: one clear message with the cause
        raise ValueError(
            f"{path!r} is neither a folder written by BevInjectedModel.save_pretrained nor a Hub repo that could be "
            f"fetched ({type(error).__name__}: {error})"
        ) from error


_INPUT_FORMS = {
    "bev": "[B, A, T, C, H, W] (float)",
    "poses": "[B, A, T, 6] (float)",
    "agent_mask": "[B, A] (bool)",
    "input_ids": "[B, S] (long)",
    "attention_mask": "[B, S] (0/1)",
    "labels": "[B, S] (long, -100 where no loss is taken)",
    "instruction_input_ids": "[B, L] (long)",
    "instruction_attention_mask": "[B, L] (0/1)",
    "rsu_position": "[B, 3] (float)",
}


def _require_tensor(name: str, value: object) -> None:
    """A `ValueError` naming the argument and its expected form when `value` is not a `torch.Tensor`."""
    if not isinstance(value, torch.Tensor):
        hint = (
            " (convert it with torch.as_tensor)"
            if isinstance(value, (list, tuple)) or hasattr(value, "__array__")
            else ""
        )
        raise ValueError(
            f"{name} must be a torch.Tensor of shape {_INPUT_FORMS[name]}, got {type(value).__name__}{hint}"
        )


def _labelled_positions(
    labels: torch.Tensor, attention_mask: torch.Tensor, placeholder_mask: torch.Tensor | None
) -> torch.BoolTensor:
    """`[B, S]` bool: where the loss is taken (a label, attended, not a placeholder). A `ValueError` with the
    count when there is no such position: the loss over zero tokens is NaN (0 / 0), and training on it would go
    on without a word."""
    labelled = (labels != IGNORE_INDEX) & attention_mask.bool()
    if placeholder_mask is not None:
        labelled &= ~placeholder_mask
    if not bool(labelled.any()):
        raise ValueError(
            f"labels label no token: all {labels.numel()} positions of labels {list(labels.shape)} are "
            f"{IGNORE_INDEX}, padding or placeholders, so the loss would be NaN; label the answer tokens, or "
            "pass labels=None"
        )
    return labelled


def _check_hidden_size(
    config: BevConnectorConfig, backbone_hidden_size: int, source: str | None = None
) -> None:
    """Raise a `ValueError` naming both sizes when a connector does not fit the backbone."""
    if config.llm_hidden_size != backbone_hidden_size:
        origin = f" loaded from {source!r}" if source else ""
        raise ValueError(
            f"hidden size mismatch: the connector{origin} has llm_hidden_size={config.llm_hidden_size} but the "
            f"backbone's hidden size is {backbone_hidden_size}; a connector only fits a backbone of its hidden size"
        )


def readout_from_answer_embeddings(
    connector: BevInjectionConnector, input_embeddings: torch.Tensor, tokenizer: PreTrainedTokenizerBase
) -> None:
    """Set the readout token's `w` and `b` so that a verdict of +1 / -1 is the LLM's input embedding of the first
    token of "Yes" / "No" (`CANDIDATE_ANSWERS`), as the answer starts in the assistant turn.

    Args:
        connector: a connector with `readout_asked_task` (its `ReadoutEmbedding` maps one verdict to `[D]`).
        input_embeddings: `[V, D]`, the frozen LLM's input embedding table.
        tokenizer: the LLM's tokenizer.
    """
    from .tasks import CANDIDATE_ANSWERS

    words = {label: {answers[label] for answers in CANDIDATE_ANSWERS.values()} for label in (0, 1)}
    if any(len(w) != 1 for w in words.values()):
        raise ValueError(f"readout_from_answers needs one answer word per label for every task, got {words}")
    ids = {}
    for label, (word,) in words.items():
        tokens = tokenizer(word, add_special_tokens=False)["input_ids"]
        if not tokens:
            raise ValueError(f"the tokenizer maps the answer {word!r} to no token")
        ids[label] = tokens[0]
    if ids[0] == ids[1]:
        raise ValueError(f"the answers {words[1]} and {words[0]} start with the same token ({ids[1]})")
    yes, no = (input_embeddings[ids[label]].detach().float() for label in (1, 0))
    embedding = connector.readout_token.embedding
    with torch.no_grad():
        embedding.weight[:, 0] = ((yes - no) / 2).to(embedding.weight)
        embedding.bias.copy_(((yes + no) / 2).to(embedding.bias))


def attach(
    model: PreTrainedModel,
    connector: BevInjectionConnector | None = None,
    tokenizer: PreTrainedTokenizerBase | None = None,
    *,
    lora_config: Any | None = None,
    placeholder_token: str = PLACEHOLDER_TOKEN,
    **config_overrides: Any,
) -> BevInjectedModel:
    """Freeze `model` and put a BEV-injection connector in front of it.

    Args:
        model: a model loaded with `AutoModelForCausalLM` or `AutoModelForImageTextToText` (Llama, Mllama /
            Llama-3.2-Vision, GPT-2, Qwen2, Llava, ...), or a `peft.PeftModel` around one (its adapter stays
            trainable). Its parameters get `requires_grad=False`; it stays in eval mode.
        connector: an existing connector; its `llm_hidden_size` must equal the backbone's hidden size. If
            `None`, a fresh one is built from `BevConnectorConfig(**config_overrides)` with `llm_hidden_size`
            and `backbone_name_or_path` taken from `model`.
        tokenizer: the backbone's tokenizer; if given, `placeholder_token` is added to it (in place; the frozen
            embedding table is not resized, see `bev_connector.prompting`) so prompts can use the placeholder
            layout. Without it only the prefix layout works, unless `placeholder_token_id` is given.
        lora_config: a `peft.LoraConfig`: wrap the frozen backbone with `get_peft_model` so a LoRA adapter trains
            together with the connector (saved side by side by `save_pretrained`).
        placeholder_token: the placeholder string.
        **config_overrides: fields of `BevConnectorConfig` for a new connector (e.g. `bev_channels=32`).
            `target_embedding_std` defaults to the standard deviation of the backbone's input embeddings, so
            the injected tokens start at the scale of the LLM's own token embeddings.

    Returns:
        `BevInjectedModel` with `backbone`, `connector`, `config`.
    """
    backbones.check_backbone(model)
    hidden = backbones.language_hidden_size(model)
    if connector is None:
        if "llm_hidden_size" in config_overrides and config_overrides["llm_hidden_size"] != hidden:
            raise ValueError(
                f"hidden size mismatch: llm_hidden_size={config_overrides['llm_hidden_size']} was asked for but the "
                f"backbone's hidden size is {hidden}"
            )
        config_overrides.setdefault("backbone_name_or_path", backbones.backbone_name(model))
        if "target_embedding_std" not in config_overrides:
            std = backbones.embedding_std(model)
            if std is not None:
                config_overrides["target_embedding_std"] = std
        config = BevConnectorConfig(**{**config_overrides, "llm_hidden_size": hidden})
        embed_weight = backbones.base_model_of(model).get_input_embeddings().weight
        connector = BevInjectionConnector(config).to(embed_weight.device)
        if config.readout_from_answers:
            if tokenizer is None:
                raise ValueError(
                    "attach(readout_from_answers=True) reads the answer words' embeddings: pass tokenizer="
                )
            readout_from_answer_embeddings(connector, embed_weight, tokenizer)
    else:
        if config_overrides:
            raise ValueError(
                f"attach(): config overrides {sorted(config_overrides)} apply only when attach() builds the "
                "connector; pass connector=None or set them on the connector's config"
            )
        if not isinstance(connector, BevInjectionConnector):
            raise ValueError(
                f"attach(connector=...) expects a BevInjectionConnector, got {type(connector).__name__}"
            )
        _check_hidden_size(connector.config, hidden)
    if lora_config is not None:
        if backbones.is_peft_model(model):
            raise ValueError(
                "attach(lora_config=...): the model is already a PeftModel; pass one or the other"
            )
        from peft import get_peft_model

        backbones.freeze(model)
        model = get_peft_model(model, lora_config)
    if tokenizer is not None:
        connector.config.placeholder_token = placeholder_token
        connector.config.placeholder_token_id = add_placeholder_token(tokenizer, placeholder_token)
    return BevInjectedModel(model, connector)
