"""Tests of ravel_jax/normalize.py against the openpi fixture's norm stats and reference arrays."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ravel_jax.errors import NormStatsError
from ravel_jax.normalize import (
    NormStats,
    NormStatsSet,
    compute_norm_stats,
    load_norm_stats,
    normalize,
    pad_to_dim,
    save_norm_stats,
    unnormalize,
)


@pytest.fixture(scope="module")
def stats(fixture_dir) -> NormStatsSet:
    return load_norm_stats(fixture_dir / "checkpoint" / "assets" / "fixture_droid_like")


def test_load_reads_openpi_json(stats, fixture_dir):
    path = fixture_dir / "checkpoint" / "assets" / "fixture_droid_like" / "norm_stats.json"
    raw = json.loads(path.read_text())["norm_stats"]
    assert sorted(stats) == ["actions", "state"]
    for key in ("state", "actions"):
        for name in ("mean", "std", "q01", "q99"):
            np.testing.assert_array_equal(getattr(stats[key], name), np.array(raw[key][name]))
        assert stats[key].dim == 8
    assert load_norm_stats(path)["state"].equals(stats["state"])


def test_quantile_normalize_matches_openpi(stats, reference):
    state = normalize(reference["raw_state"], stats["state"], use_quantiles=True)
    np.testing.assert_array_equal(state.astype(np.float32), reference["normalized_state_unpadded"])
    padded = pad_to_dim(state, 32).astype(np.float32)
    np.testing.assert_array_equal(padded, reference["state"])
    actions = normalize(reference["raw_actions"], stats["actions"], use_quantiles=True)
    np.testing.assert_array_equal(pad_to_dim(actions, 32).astype(np.float32), reference["actions"])


def test_quantile_unnormalize_round_trip_and_passes_padding(stats, reference):
    restored = unnormalize(
        reference["actions"].astype(np.float64), stats["actions"], use_quantiles=True
    )
    assert restored.shape == (2, 10, 32)
    np.testing.assert_allclose(restored[..., :8], reference["raw_actions"], rtol=0, atol=1e-6)
    np.testing.assert_array_equal(restored[..., 8:], reference["actions"][..., 8:])
    marker = np.full((3, 32), 7.0)
    np.testing.assert_array_equal(
        unnormalize(marker, stats["actions"], use_quantiles=True)[:, 8:], 7.0
    )


def test_zscore_normalize_and_unnormalize(stats, reference):
    s = stats["state"]
    x = reference["raw_state"].astype(np.float64)
    z = normalize(x, s, use_quantiles=False)
    np.testing.assert_array_equal(z, (x - s.mean) / (s.std + 1e-6))
    padded = pad_to_dim(z, 12, value=2.0)
    back = unnormalize(padded, s, use_quantiles=False)
    np.testing.assert_allclose(back[:, :8], x, rtol=0, atol=1e-12)
    # openpi pads the stats with mean 0 and std 1, so padded dims are scaled by 1 + 1e-6.
    np.testing.assert_array_equal(back[:, 8:], 2.0 * (1.0 + 1e-6))


def test_normalize_uses_the_first_dims_of_the_stats(stats, reference):
    x = reference["raw_state"][:, :5]
    full = normalize(reference["raw_state"], stats["state"], use_quantiles=True)
    np.testing.assert_array_equal(normalize(x, stats["state"], use_quantiles=True), full[:, :5])


def test_normalize_is_jittable_in_input_dtype(stats, reference):
    fn = jax.jit(lambda x: normalize(x, stats["actions"], use_quantiles=True))
    out = fn(jnp.asarray(reference["raw_actions"]))
    assert out.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(out), reference["actions"][..., :8], rtol=0, atol=1e-5)
    inverse = jax.jit(lambda x: unnormalize(x, stats["actions"], use_quantiles=True))
    np.testing.assert_allclose(
        np.asarray(inverse(jnp.asarray(reference["actions"])))[..., :8],
        reference["raw_actions"],
        rtol=0,
        atol=1e-5,
    )


def test_save_load_round_trip_is_exact(stats, tmp_path):
    no_quantiles = NormStats(mean=[0.1, 1 / 3], std=[2.0, np.pi])
    written = save_norm_stats(tmp_path / "assets" / "robot", {**stats, "extra": no_quantiles})
    assert written == tmp_path / "assets" / "robot" / "norm_stats.json"
    document = json.loads(written.read_text())
    assert document["norm_stats"]["extra"]["q01"] is None
    loaded = load_norm_stats(written)
    assert all(loaded[k].equals(v) for k, v in {**stats, "extra": no_quantiles}.items())
    assert not loaded["extra"].has_quantiles
    assert sorted(p.name for p in written.parent.iterdir()) == ["norm_stats.json"]


def test_missing_stats_key_names_file_and_key(stats, tmp_path):
    path = save_norm_stats(tmp_path, {"actions": stats["actions"]})
    loaded = load_norm_stats(tmp_path)
    with pytest.raises(NormStatsError, match=r"norm_stats\.json: no norm stats for 'state'"):
        loaded["state"]
    assert str(path) in loaded.source
    assert "state" not in loaded


def test_missing_quantiles_when_quantiles_are_asked_for(tmp_path):
    save_norm_stats(tmp_path, {"state": NormStats(mean=[0.0, 0.0], std=[1.0, 1.0])})
    loaded = load_norm_stats(tmp_path)
    with pytest.raises(NormStatsError, match=r"norm_stats\.json: state: missing 'q01'/'q99'"):
        normalize(np.zeros(2), loaded["state"], use_quantiles=True)
    np.testing.assert_allclose(
        normalize(np.ones(2), loaded["state"], use_quantiles=False), 1 / (1 + 1e-6)
    )


@pytest.mark.parametrize(
    "content, message",
    [
        ('{"state": {}}', "no top-level 'norm_stats' object"),
        ('{"norm_stats": {"state": {"mean": [0.0]}}}', "state: missing 'std'"),
        ('{"norm_stats": {"state": {"mean": [0.0], "std": [1.0, 2.0]}}}', "disagree in length"),
        ('{"norm_stats": {"state": {"mean": [0], "std": [1], "q01": [0]}}}', "not 'q99'"),
        ("{not json", "not valid JSON"),
    ],
)
def test_malformed_files_raise_with_the_file_named(tmp_path, content, message):
    path = tmp_path / "norm_stats.json"
    path.write_text(content)
    with pytest.raises(NormStatsError, match=message) as info:
        load_norm_stats(path)
    assert str(path) in str(info.value)


def test_missing_file_is_named(tmp_path):
    with pytest.raises(NormStatsError, match=str(tmp_path / "nowhere" / "norm_stats.json")):
        load_norm_stats(tmp_path / "nowhere")


def test_width_mismatches_raise(stats):
    with pytest.raises(NormStatsError, match="stats have 8 dims but the data to normalize has 9"):
        normalize(np.zeros((2, 9)), stats["state"], use_quantiles=True)
    with pytest.raises(NormStatsError, match="data to unnormalize has only 7"):
        unnormalize(np.zeros((2, 7)), stats["actions"], use_quantiles=True)
    with pytest.raises(ValueError, match="cannot pad shape"):
        pad_to_dim(np.zeros((2, 33)), 32)


def test_compute_norm_stats_exact():
    rng = np.random.default_rng(0)
    chunks = [rng.normal(size=(4, 10, 3)) for _ in range(5)]
    computed = compute_norm_stats(chunks)
    flat = np.concatenate([c.reshape(-1, 3) for c in chunks])
    np.testing.assert_array_equal(computed.mean, flat.mean(0))
    np.testing.assert_array_equal(computed.std, flat.std(0))
    ramp = compute_norm_stats([np.arange(101.0)[:, None]])
    np.testing.assert_allclose([ramp.q01[0], ramp.q99[0]], [1.0, 99.0], rtol=0, atol=1e-12)
    with pytest.raises(NormStatsError, match=r"array 1 has shape \(2, 4\); expected \[\.\.\., 3\]"):
        compute_norm_stats([np.zeros((2, 3)), np.zeros((2, 4))])
    with pytest.raises(NormStatsError, match="no data"):
        compute_norm_stats([])
