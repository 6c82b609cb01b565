"""Keep secrets out of everything the package writes: command lines, cards, logs and argument dumps.

A command line is recorded so that a run can be reproduced (model and dataset cards, `results.json`), and a card is
pushed to the Hub. A Hub token given as `--hub_token hf_...` or in `HF_TOKEN` must never reach either. Two rules
apply, both to every recorded text:

- by name: the value of a flag or environment variable whose name says it holds a secret (`--hub_token`,
  `--api_key`, `--db_password`, `HF_TOKEN`, ...) is replaced by `REDACTED`. Names that merely mention a token of
  the text (`--placeholder_token`, `--use_readout_token`, `--max_new_tokens`) are not secrets;
- by value: anything shaped like a Hugging Face token (`hf_` + 30 or more letters and digits) and the current value
  of every secret-named environment variable are replaced wherever they appear.
"""

from __future__ import annotations

import os
import re
import shlex
from collections.abc import Mapping, Sequence
from typing import Any

REDACTED = "<redacted>"

_SECRET_WORDS = frozenset({"secret", "secrets", "password", "passwd", "passphrase", "credential", "credentials",
                           "apikey", "authorization"})  # fmt: skip
_KEY_WORDS = frozenset(
    {"token", "key"}
)  # secret as a name's last word, unless a qualifier below says otherwise
# Qualifiers that make "<qualifier>_token" / "<qualifier>_key" a text token or a mapping key, not a secret.
_BENIGN_QUALIFIERS = frozenset({
    "placeholder", "readout", "link", "pad", "bos", "eos", "unk", "sep", "cls", "mask", "special", "image",
    "audio", "video", "text", "sort", "dict", "label", "labels", "ignore", "column", "metric", "group", "task",
    "sample", "split", "cache", "start", "end", "answer", "query", "instruction", "bev", "ego",
})  # fmt: skip
_HF_TOKEN_SHAPE = re.compile(r"hf_[A-Za-z0-9]{30,}")
_MIN_SECRET_LENGTH = (
    6  # shorter environment values ("1", "true") are flags, and replacing them would garble text
)


def is_secret_name(name: str) -> bool:
    """Whether a flag, field or environment variable called `name` holds a secret.

    `name` may carry leading dashes and a `=value` tail (`--hub_token=...`); case and `-` / `_` / `.` separators
    do not matter. `--hub_token`, `HF_TOKEN`, `token`, `--openai_api_key` and `--db_password` are secrets;
    `--placeholder_token`, `--use_readout_token`, `--num_query_tokens` and `--ignore_keys` are not.
    """
    words = [w for w in re.split(r"[_\-.]+", name.lstrip("-").split("=", 1)[0].lower()) if w]
    if not words:
        return False
    if any(w in _SECRET_WORDS for w in words) or "apikey" in "".join(words):
        return True
    if words[-1] not in _KEY_WORDS:
        return False
    if words[0] in {"use", "num", "max", "min", "add", "include"}:  # switches and counts about tokens
        return False
    return len(words) == 1 or words[-2] not in _BENIGN_QUALIFIERS


def _environment_secrets(environ: Mapping[str, str] | None = None) -> list[str]:
    """Values of the secret-named environment variables, longest first (so no secret is replaced in part)."""
    environ = os.environ if environ is None else environ
    values = {v for k, v in environ.items() if is_secret_name(k) and len(v) >= _MIN_SECRET_LENGTH}
    return sorted(values, key=len, reverse=True)


def redact_text(text: str, environ: Mapping[str, str] | None = None) -> str:
    """`text` with every token-shaped string and every secret environment value replaced by `REDACTED`."""
    for secret in _environment_secrets(environ):
        text = text.replace(secret, REDACTED)
    return _HF_TOKEN_SHAPE.sub(REDACTED, text)


def redact_argv(argv: Sequence[str]) -> list[str]:
    """`argv` with the value of every secret-named flag (`--flag value` or `--flag=value`) replaced.

    Values of other flags pass through `redact_text`, so a token given under an unexpected flag name is caught
    by its shape or by matching a secret environment variable.
    """
    out: list[str] = []
    redact_next = False
    for arg in argv:
        if redact_next:
            out.append(REDACTED)
            redact_next = False
            continue
        if arg.startswith("-") and is_secret_name(arg):
            if "=" in arg:
                out.append(arg.split("=", 1)[0] + "=" + REDACTED)
            else:
                out.append(arg)
                redact_next = True
            continue
        out.append(redact_text(arg))
    return out


def command_line(program: str, argv: Sequence[str]) -> str:
    """The shell command `program argv...`, quoted and with its secrets redacted: what cards and logs record."""
    return " ".join([program, *map(shlex.quote, redact_argv(list(argv)))])


def redact_mapping(values: Mapping[str, Any]) -> dict[str, Any]:
    """A copy of `values` (nested mappings and lists too) with secret-named keys and secret-shaped strings redacted."""

    def clean(key: str | None, value: Any) -> Any:
        if key is not None and is_secret_name(key) and value not in (None, "", False):
            return REDACTED
        if isinstance(value, Mapping):
            return {k: clean(str(k), v) for k, v in value.items()}
        if isinstance(value, list | tuple):
            return [clean(None, v) for v in value]
        if isinstance(value, str):
            return redact_text(value)
        return value

    return clean(None, values)
