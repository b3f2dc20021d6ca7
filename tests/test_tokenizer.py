"""Tests of ravel_jax/tokenizer.py: openpi's prompt formats on the fixture's stand-in tokenizer."""

import logging

import numpy as np
import pytest

from ravel_jax.errors import TokenizerError
from ravel_jax.tokenizer import PaligemmaTokenizer, clean_prompt, discretize_state, format_prompt


@pytest.fixture(scope="module")
def tokenizer(fixture_dir) -> PaligemmaTokenizer:
    return PaligemmaTokenizer(fixture_dir / "tokenizer" / "standin_spm.model", max_len=48)


def test_discretize_state_matches_reference(reference):
    for i in range(2):
        np.testing.assert_array_equal(
            discretize_state(reference["normalized_state_unpadded"][i].astype(np.float64)),
            reference["discretized_state"][i],
        )


def test_discretize_state_edges():
    values = np.array([-1.5, -1.0, -0.9921875, 0.0, 0.9921874, 0.9921875, 1.0, 3.0])
    np.testing.assert_array_equal(discretize_state(values), [-1, 0, 1, 128, 254, 255, 255, 255])


def test_pi05_prompt_text_and_tokens_match_reference(tokenizer, reference):
    for i in range(2):
        state = reference["normalized_state_unpadded"][i].astype(np.float64)
        prompt = str(reference["prompt"][i])
        assert format_prompt(prompt, state) == str(reference["tokenizer_input_text"][i])
        ids, mask = tokenizer.tokenize(prompt, state)
        assert ids.dtype == np.int32 and mask.dtype == np.bool_
        np.testing.assert_array_equal(ids, reference["tokenized_prompt"][i])
        np.testing.assert_array_equal(mask, reference["tokenized_prompt_mask"][i])
    assert reference["tokenized_prompt_mask"].sum(axis=1).tolist() == [46, 45]


def test_cleaning():
    assert clean_prompt("  fold_the towel\n") == "fold the towel"
    assert clean_prompt("Open the\nDrawer") == "Open the Drawer"


def test_prompt_without_state_is_bos_text_newline(tokenizer):
    ids, mask = tokenizer.tokenize("pick_up the red cube\n")
    with_newline = tokenizer.encode_text("pick up the red cube")
    n = int(mask.sum())
    assert ids[:n].tolist() == with_newline
    assert (
        with_newline[0] == 2 and with_newline[-1] == 4
    )  # BOS, then the "\n" piece of the stand-in
    assert not mask[n:].any() and (ids[n:] == 0).all()
    assert mask[:n].all()


def test_truncation_warns_and_fills_the_mask(fixture_dir, caplog):
    short = PaligemmaTokenizer(fixture_dir / "tokenizer" / "standin_spm.model", max_len=8)
    full = short.encode_text("pick up the red cube and then fold the towel")
    assert len(full) > 8
    with caplog.at_level(logging.WARNING, logger="ravel_jax.tokenizer"):
        ids, mask = short.tokenize("pick up the red cube and then fold the towel")
    assert ids.tolist() == full[:8] and mask.all()
    assert f"prompt is {len(full)} tokens, longer than max_len=8" in caplog.text


def test_missing_or_bad_model_file(tmp_path):
    with pytest.raises(TokenizerError, match="nothing.model: SentencePiece model not found"):
        PaligemmaTokenizer(tmp_path / "nothing.model")
    bad = tmp_path / "bad.model"
    bad.write_bytes(b"not a model")
    with pytest.raises(TokenizerError, match="bad.model: not a loadable SentencePiece model"):
        PaligemmaTokenizer(bad)
