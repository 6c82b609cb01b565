"""Tiny random backbones and tokenizers for tests, the `tiny` recipe and quick experiments.

Nothing here downloads anything: every model is built from a small config with random weights (seeded), and its
tokenizer is a byte-level BPE trained in well under a second on a built-in corpus of the project's instruction
and answer vocabulary. A tiny backbone cannot answer anything; it exercises the exact code paths of the real
families (Llama, Llama-3.2-Vision / Mllama, GPT-2, Qwen2, Llava) at a size that runs in milliseconds.

    >>> from bev_connector.backbones.tiny_models import build_tiny_backbone
    >>> model, tokenizer = build_tiny_backbone("llama", seed=0)
"""

from __future__ import annotations

import torch
from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
from transformers import PreTrainedModel, PreTrainedTokenizerFast

TINY_FAMILIES = ("llama", "mllama", "gpt2", "qwen2", "llava")

# Sentences in the style of the three tasks' instructions and answers; enough to give BPE useful merges.
TINY_CORPUS = (
    "Is there a line-of-sight path between the roadside unit and the ego vehicle?",
    "Yes, the link is line-of-sight. No, the link is non-line-of-sight because a truck blocks the path.",
    "Is the communication link available? The received power is above -80 dBm, so the link is available.",
    "No, the link is not available: the received power is below the threshold.",
    "Will the link be blocked in the next 3 time steps?",
    "Yes, a bus is expected to block the line of sight in about 2 time steps.",
    "No, the link is expected to stay clear over the next three time steps.",
    "A van, a car, a truck and a bus drive past the RSU at the intersection at night and in the rain.",
    "LoS NLoS V2I mmWave beam blockage helper vehicle BEV map ego frame answer question instruction",
    "Predict the link state from the bird's-eye view of the ego vehicle and its helpers.",
    "You are an assistant for vehicle-to-infrastructure link prediction. Answer yes or no and give a reason.",
    "0 1 2 3 4 5 6 7 8 9 10 dB dBm GHz metres seconds frames",
)

PAD_TOKEN = "<pad>"
BOS_TOKEN = "<s>"
EOS_TOKEN = "</s>"
ROLE_TOKENS = ("<|system|>", "<|user|>", "<|assistant|>")
IMAGE_TOKEN = (
    "<|image|>"  # Mllama's / Llava's image placeholder, present only in the VLM families' tokenizers
)

# A minimal chat template in the usual Jinja form: one role token per turn, turns closed by the EOS token.
TINY_CHAT_TEMPLATE = (
    "{% for message in messages %}"
    "{{ '<|' + message['role'] + '|>\n' }}"
    "{% if message['content'] is string %}{{ message['content'] }}"
    "{% else %}{% for part in message['content'] %}"
    "{% if part['type'] == 'image' %}{{ '<|image|>' }}{% elif part['type'] == 'text' %}{{ part['text'] }}{% endif %}"
    "{% endfor %}{% endif %}"
    "{{ '</s>\n' }}"
    "{% endfor %}"
    "{% if add_generation_prompt %}{{ '<|assistant|>\n' }}{% endif %}"
)


def build_tiny_tokenizer(vocab_size: int = 320, with_image_token: bool = False) -> PreTrainedTokenizerFast:
    """Train a byte-level BPE tokenizer on `TINY_CORPUS` (deterministic, < 1 s) with pad/bos/eos and a chat template.

    Byte-level pre-tokenisation means any text encodes without unknown tokens. Special tokens come first in the
    vocabulary (`<pad>` is id 0). With `with_image_token` it also holds `<|image|>` (for Mllama and Llava).
    """
    special = [PAD_TOKEN, BOS_TOKEN, EOS_TOKEN, *ROLE_TOKENS] + ([IMAGE_TOKEN] if with_image_token else [])
    backend = Tokenizer(models.BPE())
    backend.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    backend.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        special_tokens=special,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    backend.train_from_iterator(TINY_CORPUS, trainer=trainer)
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=backend,
        pad_token=PAD_TOKEN,
        bos_token=BOS_TOKEN,
        eos_token=EOS_TOKEN,
        padding_side="left",
    )
    tokenizer.chat_template = TINY_CHAT_TEMPLATE
    return tokenizer


def _build_model(family: str, tokenizer: PreTrainedTokenizerFast, hidden_size: int) -> PreTrainedModel:
    """Instantiate the tiny model of one family with ids taken from `tokenizer` (weights from the global RNG)."""
    vocab = len(tokenizer)
    ids = {
        "pad_token_id": tokenizer.pad_token_id,
        "bos_token_id": tokenizer.bos_token_id,
        "eos_token_id": tokenizer.eos_token_id,
    }
    decoder = {
        "hidden_size": hidden_size,
        "intermediate_size": 2 * hidden_size,
        "num_hidden_layers": 2,
        "num_attention_heads": 4,
    }
    if family == "llama":
        from transformers import LlamaConfig, LlamaForCausalLM

        config = LlamaConfig(
            vocab_size=vocab, num_key_value_heads=2, max_position_embeddings=512, **decoder, **ids
        )
        return LlamaForCausalLM(config)
    if family == "qwen2":
        from transformers import Qwen2Config, Qwen2ForCausalLM

        config = Qwen2Config(
            vocab_size=vocab, num_key_value_heads=2, max_position_embeddings=512, **decoder, **ids
        )
        return Qwen2ForCausalLM(config)
    if family == "gpt2":
        from transformers import GPT2Config, GPT2LMHeadModel

        config = GPT2Config(
            vocab_size=vocab,
            n_positions=512,
            n_embd=hidden_size,
            n_layer=2,
            n_head=4,
            n_inner=2 * hidden_size,
            **ids,
        )
        return GPT2LMHeadModel(config)
    if family == "mllama":
        from transformers import (
            MllamaConfig,
            MllamaForConditionalGeneration,
            MllamaTextConfig,
            MllamaVisionConfig,
        )

        vision = MllamaVisionConfig(
            hidden_size=16,
            num_hidden_layers=2,
            num_global_layers=1,
            attention_heads=2,
            intermediate_size=32,
            image_size=16,
            patch_size=8,
            max_num_tiles=1,
            supported_aspect_ratios=[[1, 1]],
            intermediate_layers_indices=[0],
            vision_output_dim=32,  # hidden_size * (len(intermediate_layers_indices) + 1)
        )
        # Mllama's text table has 8 rows more than `vocab_size` (the real model's reserved tokens).
        text = MllamaTextConfig(
            vocab_size=vocab,
            num_key_value_heads=2,
            cross_attention_layers=[1],
            max_position_embeddings=512,
            **decoder,
            **ids,
        )
        config = MllamaConfig(
            vision_config=vision,
            text_config=text,
            image_token_index=tokenizer.convert_tokens_to_ids(IMAGE_TOKEN),
        )
        model = MllamaForConditionalGeneration(config)
        # Mllama initialises its cross-attention gates (and the vision gates) at 0, which would hide the images
        # from the text completely; a trained model's gates are open, so open them here too.
        with torch.no_grad():
            for name, parameter in model.named_parameters():
                if name.endswith("gate") or name.endswith("_gate"):
                    parameter.fill_(1.0)
        return model
    if family == "llava":
        from transformers import CLIPVisionConfig, LlamaConfig, LlavaConfig, LlavaForConditionalGeneration

        vision = CLIPVisionConfig(
            hidden_size=16,
            intermediate_size=32,
            num_hidden_layers=2,
            num_attention_heads=2,
            image_size=16,
            patch_size=8,
            projection_dim=16,
        )
        text = LlamaConfig(
            vocab_size=vocab, num_key_value_heads=2, max_position_embeddings=512, **decoder, **ids
        )
        config = LlavaConfig(
            vision_config=vision,
            text_config=text,
            image_token_index=tokenizer.convert_tokens_to_ids(IMAGE_TOKEN),
            vision_feature_layer=-1,
            image_seq_length=4,
        )
        return LlavaForConditionalGeneration(config)
    raise ValueError(f"build_tiny_backbone: family must be one of {TINY_FAMILIES}, got {family!r}")


def build_tiny_backbone(
    family: str, seed: int = 0, hidden_size: int = 32
) -> tuple[PreTrainedModel, PreTrainedTokenizerFast]:
    """A tiny random model of `family` (one of `TINY_FAMILIES`) and its tokenizer, deterministic in `seed`.

    Sizes: hidden `hidden_size` (a multiple of 8; default 32), 2 decoder layers, a ~320-token vocabulary (roughly 0.03-0.1 M parameters). The Mllama and
    Llava models take 16x16 images (one tile / one 2x2-patch image). The model is returned in eval mode; its
    `name_or_path` is `"tiny-random-<family>"`.
    """
    if family not in TINY_FAMILIES:
        raise ValueError(f"build_tiny_backbone: family must be one of {TINY_FAMILIES}, got {family!r}")
    if not isinstance(hidden_size, int) or hidden_size <= 0 or hidden_size % 8:
        raise ValueError(
            f"build_tiny_backbone: hidden_size must be a positive multiple of 8, got {hidden_size!r}"
        )
    tokenizer = build_tiny_tokenizer(with_image_token=family in ("mllama", "llava"))
    # Seed a private generator state so the caller's global RNG stays as it was.
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = _build_model(family, tokenizer, hidden_size)
    model.name_or_path = f"tiny-random-{family}"
    model.config.name_or_path = model.name_or_path
    return model.eval(), tokenizer
