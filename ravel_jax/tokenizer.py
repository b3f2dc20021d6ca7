"""openpi's PaliGemma prompt tokenizer: prompt formats, state discretisation, padding.

Two prompt formats, as openpi's `PaligemmaTokenizer.tokenize`:

* without state (pi0, and pi0.5 with `discrete_state_input=False` such as `pi05_libero`):
  `BOS + encode(text) + encode("\\n")`, the newline tokenized on its own;
* with state (pi0.5 `discrete_state_input=True`, e.g. `pi05_droid`, `pi05_base`):
  `BOS + encode("Task: {text}, State: {s_1 s_2 ... s_d};\\nAction: ")`, where s_i are the
  256-bin discretised values of the normalised, unpadded state (`discretize_state`).

The text is cleaned first: `strip()`, then "_" -> " ", then "\\n" -> " " (no lowercasing). Ids are
padded with 0 and mask False up to `max_len`; longer prompts are truncated with a logged warning.
"""

from __future__ import annotations

import logging
import os
import pathlib

import numpy as np
import sentencepiece

from ravel_jax.errors import TokenizerError

logger = logging.getLogger(__name__)

_STATE_BINS = np.linspace(-1.0, 1.0, 256 + 1)[:-1]


def clean_prompt(prompt: str) -> str:
    return prompt.strip().replace("_", " ").replace("\n", " ")


def discretize_state(state: np.ndarray) -> np.ndarray:
    """Bins a normalised state [d] into int [d] in -1..255.

    `digitize(x, linspace(-1, 1, 257)[:-1]) - 1`: values below -1 give -1 and values
    >= 0.9921875 give 255 (no clipping into 0..255).
    """
    return np.digitize(np.asarray(state), _STATE_BINS) - 1


def format_prompt(prompt: str, state: np.ndarray | None = None) -> str:
    """The exact text that is encoded: the cleaned prompt, or the pi0.5 discrete-state string.

    `state` [d] is the quantile-normalised state before padding.
    """
    text = clean_prompt(prompt)
    if state is None:
        return text
    state_text = " ".join(str(int(s)) for s in discretize_state(state))
    return f"Task: {text}, State: {state_text};\nAction: "


class PaligemmaTokenizer:
    """SentencePiece tokenizer for pi0 / pi0.5 prompts of at most `max_len` tokens.

    `model_path` is a SentencePiece model file: PaliGemma's `paligemma_tokenizer.model` for real
    checkpoints, or a stand-in with the same special ids (pad 0, eos 1, bos 2).
    """

    def __init__(self, model_path: str | os.PathLike, max_len: int = 48):
        path = pathlib.Path(model_path)
        if not path.is_file():
            raise TokenizerError(f"{path}: SentencePiece model not found")
        try:
            self._processor = sentencepiece.SentencePieceProcessor(model_file=str(path))
        except (OSError, RuntimeError) as err:
            raise TokenizerError(f"{path}: not a loadable SentencePiece model ({err})") from err
        if max_len < 1:
            raise ValueError(f"max_len must be positive, got {max_len}")
        self.model_path = path
        self.max_len = max_len

    @property
    def vocab_size(self) -> int:
        return self._processor.vocab_size()

    def encode_text(self, prompt: str, state: np.ndarray | None = None) -> list[int]:
        """Token ids before padding or truncation (BOS first)."""
        text = format_prompt(prompt, state)
        ids = self._processor.encode(text, add_bos=True)
        if state is None:
            ids += self._processor.encode("\n")
        return ids

    def tokenize(
        self, prompt: str, state: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Returns (ids int32 [max_len], mask bool [max_len]); pass `state` for the pi0.5 format."""
        ids = self.encode_text(prompt, state)
        if len(ids) > self.max_len:
            logger.warning(
                "prompt is %d tokens, longer than max_len=%d; truncating: %r",
                len(ids),
                self.max_len,
                prompt,
            )
            ids = ids[: self.max_len]
        tokens = np.zeros(self.max_len, dtype=np.int32)
        tokens[: len(ids)] = ids
        mask = np.arange(self.max_len) < len(ids)
        return tokens, mask
