"""Prompts for a BEV-injected LLM: the `<bev>` placeholder token, chat-formatted prompts and training encodings.

Two layouts put the connector's `N_inj` tokens (`[F'_ego; F_bev]`) into the LLM's input:

- `"placeholder"` (default; works with chat templates): the prompt holds the placeholder token `<bev>` repeated
  `N_inj` times where the tokens go; `BevInjectedModel` replaces those positions with `masked_scatter`, the way
  InstructBLIP does in transformers.
- `"prefix"` (the paper's `[L_inst; F'_ego; F_bev]`): the instruction goes in `instruction_input_ids`, the
  tokens follow it, and `input_ids` hold what comes after: a short answer cue (`PREFIX_ANSWER_PROMPT`) and,
  when training, the answer.

The placeholder is an *added special token* of the tokenizer. Its id may lie past the end of the frozen
embedding table (it does for most tokenizers, whose vocabulary fills the table): that is fine, because the
wrapper never looks the placeholder up; it swaps the id for 0 before the embedding lookup and then overwrites
those positions. So no embedding table is resized, for any family.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from transformers import AddedToken, BatchEncoding, PreTrainedTokenizerBase

from .tasks import IGNORE_INDEX

PLACEHOLDER_TOKEN = "<bev>"
LAYOUTS = ("placeholder", "prefix")
# What follows the injected tokens in the prefix layout, before the answer.
PREFIX_ANSWER_PROMPT = "\nAnswer:\n"
# Used when the tokenizer has no chat template (e.g. GPT-2).
PLAIN_PROMPT = "{placeholders}Question: {instruction}\nAnswer:"


def add_placeholder_token(tokenizer: PreTrainedTokenizerBase, token: str = PLACEHOLDER_TOKEN) -> int:
    """Make `token` an added special token of `tokenizer` (in place, idempotent) and return its id.

    A special token is never split by the tokenizer, so `token * N` encodes to exactly `N` ids, and it is
    dropped by `decode(..., skip_special_tokens=True)`.
    """
    if token not in tokenizer.get_vocab():
        tokenizer.add_tokens([AddedToken(token, special=True, normalized=False)], special_tokens=True)
    token_id = tokenizer.convert_tokens_to_ids(token)
    if not isinstance(token_id, int) or token_id == tokenizer.unk_token_id:
        raise ValueError(f"add_placeholder_token: the tokenizer could not add {token!r} as a special token")
    return token_id


def expand_placeholders(num_injected_tokens: int, token: str = PLACEHOLDER_TOKEN) -> str:
    """The placeholder string for `num_injected_tokens` injected tokens: `token` repeated that many times."""
    if num_injected_tokens <= 0:
        raise ValueError(f"num_injected_tokens must be a positive integer, got {num_injected_tokens!r}")
    return token * num_injected_tokens


def format_prompt(
    tokenizer: PreTrainedTokenizerBase,
    instruction: str,
    num_injected_tokens: int,
    *,
    system: str | None = None,
    num_images: int = 0,
    placeholder_token: str = PLACEHOLDER_TOKEN,
) -> str:
    """The generation prompt (text) of one instruction in the placeholder layout.

    The user turn holds `num_images` image parts (for a VLM that also sees the ego cameras natively, e.g.
    Mllama's `<|image|>`), then the placeholders, a newline and the instruction. With a chat template the prompt
    ends with the assistant's turn header; without one it is `PLAIN_PROMPT`. Encode it with
    `add_special_tokens=False` (a chat template already holds the BOS text when the model uses one).
    """
    placeholders = expand_placeholders(num_injected_tokens, placeholder_token)
    if tokenizer.chat_template is None:
        if num_images:
            raise ValueError("format_prompt: num_images needs a tokenizer with a chat template")
        return PLAIN_PROMPT.format(placeholders=placeholders, instruction=instruction)
    text = f"{placeholders}\n{instruction}"
    content: str | list[dict[str, str]] = text
    if num_images:
        content = [{"type": "image"}] * num_images + [{"type": "text", "text": text}]
    messages = ([{"role": "system", "content": system}] if system else []) + [
        {"role": "user", "content": content}
    ]
    return tokenizer.apply_chat_template(messages, add_generation_prompt=True, tokenize=False)


def _left_pad(rows: Sequence[list[int]], pad_value: int) -> torch.Tensor:
    width = max((len(row) for row in rows), default=0)
    return torch.tensor([[pad_value] * (width - len(row)) + list(row) for row in rows], dtype=torch.long)


def encode_examples(
    tokenizer: PreTrainedTokenizerBase,
    instructions: Sequence[str],
    answers: Sequence[str] | None = None,
    *,
    num_injected_tokens: int,
    layout: str = "placeholder",
    system: str | None = None,
    num_images: int = 0,
    placeholder_token: str = PLACEHOLDER_TOKEN,
) -> BatchEncoding:
    """Tokenise a batch of instructions (and answers, for training) for `BevInjectedModel`.

    Returns left-padded tensors (`B` rows):
      - placeholder layout: `input_ids`, `attention_mask` `[B, S]` = prompt (see `format_prompt`) + answer + EOS;
      - prefix layout: `instruction_input_ids`, `instruction_attention_mask` `[B, L]` (the raw instruction,
        with the tokenizer's own special tokens, e.g. BOS), and `input_ids`, `attention_mask` `[B, S]` holding
        the answer cue `PREFIX_ANSWER_PROMPT` + answer + EOS (the cue alone without answers);
      - with answers, `labels` `[B, S]`: the answer and EOS ids, `-100` on the prompt and on padding.
    """
    if layout not in LAYOUTS:
        raise ValueError(f"encode_examples: layout must be one of {LAYOUTS}, got {layout!r}")
    if answers is not None and len(answers) != len(instructions):
        raise ValueError(
            f"encode_examples: got {len(instructions)} instructions but {len(answers)} answers (one per instruction)"
        )
    if tokenizer.pad_token_id is None:
        raise ValueError("encode_examples: the tokenizer needs a pad token (set tokenizer.pad_token)")
    if layout == "placeholder":
        add_placeholder_token(tokenizer, placeholder_token)
        prompts = [
            format_prompt(
                tokenizer,
                text,
                num_injected_tokens,
                system=system,
                num_images=num_images,
                placeholder_token=placeholder_token,
            )
            for text in instructions
        ]
        prompt_ids = tokenizer(prompts, add_special_tokens=False)["input_ids"]
    else:
        # The answer cue after the injected tokens: the frozen LLM sees where its answer starts.
        prompt_ids = [
            tokenizer(PREFIX_ANSWER_PROMPT, add_special_tokens=False)["input_ids"] for _ in instructions
        ]
    eos = [tokenizer.eos_token_id] if tokenizer.eos_token_id is not None else []
    answer_ids = (
        [ids + eos for ids in tokenizer(list(answers), add_special_tokens=False)["input_ids"]]
        if answers is not None
        else [[] for _ in instructions]
    )
    rows = [prompt + answer for prompt, answer in zip(prompt_ids, answer_ids, strict=True)]
    encoding = {
        "input_ids": _left_pad(rows, tokenizer.pad_token_id),
        "attention_mask": _left_pad([[1] * len(row) for row in rows], 0),
    }
    if answers is not None:
        label_rows = [[IGNORE_INDEX] * len(p) + a for p, a in zip(prompt_ids, answer_ids, strict=True)]
        encoding["labels"] = _left_pad(label_rows, IGNORE_INDEX)
    if layout == "prefix":
        instruction_ids = tokenizer(list(instructions))["input_ids"]
        encoding["instruction_input_ids"] = _left_pad(instruction_ids, tokenizer.pad_token_id)
        encoding["instruction_attention_mask"] = _left_pad([[1] * len(row) for row in instruction_ids], 0)
    return BatchEncoding(encoding)
