"""openpi checkpoint I/O against the openpi-written fixture checkpoints (both stored forms)."""

import hashlib
import json
import os
import pathlib
import re
import shutil
import weakref

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import orbax.checkpoint as ocp
import pytest

from ravel_jax.checkpoints import openpi
from ravel_jax.config import GemmaConfig, Pi0Config, SiglipConfig, fixture_config
from ravel_jax.errors import CheckpointError, CheckpointMismatchError, NormStatsError
from ravel_jax.models.pi0 import param_shapes
from ravel_jax.normalize import load_norm_stats

ASSET_ID = "fixture_droid_like"
Q_EINSUM = "PaliGemma/llm/layers/attn/q_einsum/w"


def parse_listing(lines) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """`path<TAB>(shape)<TAB>dtype` lines -> {path: (shape, dtype)}."""
    listing = {}
    for line in lines:
        path, shape, dtype = line.split("\t")
        listing[path] = (tuple(int(n) for n in re.findall(r"\d+", shape)), np.dtype(dtype))
    return listing


def reference_listings(fixture_dir) -> list[dict[str, tuple[tuple[int, ...], np.dtype]]]:
    """The sections of params_openpi_reference_sizes.txt: [debug size, production size]."""
    sections: list[list[str]] = []
    for line in (fixture_dir / "params_openpi_reference_sizes.txt").read_text().splitlines():
        if line.startswith("## openpi") or line.startswith("## production"):
            sections.append([])
        elif line and not line.startswith("#"):
            sections[-1].append(line)
    return [parse_listing(section) for section in sections]


def as_structs(listing) -> dict:
    return openpi.unflatten(
        {path: jax.ShapeDtypeStruct(shape, dtype) for path, (shape, dtype) in listing.items()}
    )


def to_pi0(flat: dict) -> dict:
    """A pi0 tree of the fixture's sizes: plain expert norms, state_proj and the action-time MLP."""
    adaptive = ("time_mlp", "norm_1/Dense_0")
    out = {p: v for p, v in flat.items() if not any(part in p for part in adaptive)}
    width = flat["action_in_proj/kernel"].shape[1]
    depth = flat[Q_EINSUM].shape[0]
    out["PaliGemma/llm/layers/pre_attention_norm_1/scale"] = np.zeros((depth, width), np.float32)
    out["PaliGemma/llm/layers/pre_ffw_norm_1/scale"] = np.zeros((depth, width), np.float32)
    out["PaliGemma/llm/final_norm_1/scale"] = np.zeros((width,), np.float32)
    out["state_proj/kernel"] = np.zeros((32, width), np.float32)
    out["state_proj/bias"] = np.zeros((width,), np.float32)
    out["action_time_mlp_in/kernel"] = np.zeros((2 * width, width), np.float32)
    out["action_time_mlp_in/bias"] = np.zeros((width,), np.float32)
    out["action_time_mlp_out/kernel"] = np.zeros((width, width), np.float32)
    out["action_time_mlp_out/bias"] = np.zeros((width,), np.float32)
    return out


def bits(x) -> np.ndarray:
    x = np.asarray(x)
    return x.view(np.dtype(f"u{x.dtype.itemsize}"))


def assert_bitwise_equal(a: dict, b: dict) -> None:
    fa, fb = openpi.flatten(a), openpi.flatten(b)
    assert list(fa) == list(fb)
    for path in fa:
        assert fa[path].dtype == fb[path].dtype, path
        assert fa[path].shape == fb[path].shape, path
        np.testing.assert_array_equal(bits(fa[path]), bits(fb[path]), err_msg=path)


def tree_digest(root: pathlib.Path) -> dict[str, str]:
    """{relative path: sha256} of every file under root (or {} if root is absent)."""
    if not root.exists():
        return {}
    return {
        str(f.relative_to(root)): hashlib.sha256(f.read_bytes()).hexdigest()
        for f in sorted(root.rglob("*"))
        if f.is_file()
    }


def writable_copy(src: pathlib.Path, dest: pathlib.Path) -> pathlib.Path:
    shutil.copytree(src, dest)
    for path in [dest, *dest.rglob("*")]:
        os.chmod(path, 0o755 if path.is_dir() else 0o644)
    return dest


@pytest.fixture(scope="module")
def listing(fixture_dir):
    lines = (fixture_dir / "params.txt").read_text().splitlines()
    return parse_listing(line for line in lines if line and not line.startswith("#"))


@pytest.fixture(scope="module")
def params(fixture_dir):
    return openpi.read_params(fixture_dir / "checkpoint" / "params", progress=False)


@pytest.fixture(scope="module")
def params_bf16(fixture_dir):
    return openpi.read_params(fixture_dir / "checkpoint" / "params", jnp.bfloat16, progress=False)


# ----------------------------------------------------------------------------------------------
# Reading
# ----------------------------------------------------------------------------------------------


def test_both_stored_forms_read_to_the_same_tree(fixture_dir, params):
    stored = ocp.PyTreeCheckpointHandler().metadata
    value_form = openpi.flatten(stored(fixture_dir / "checkpoint" / "params").tree)
    pure_form = openpi.flatten(stored(fixture_dir / "checkpoint_pure_dict" / "params").tree)
    assert all(path.endswith("/value") for path in value_form)
    assert not any(path.endswith("/value") for path in pure_form)

    pure = openpi.read_params(fixture_dir / "checkpoint_pure_dict" / "params", progress=False)
    assert_bitwise_equal(params, pure)
    assert all(isinstance(leaf, jax.Array) for leaf in jax.tree.leaves(params))


@pytest.mark.parametrize("form", ["checkpoint", "checkpoint_pure_dict"])
def test_paths_shapes_and_dtypes_equal_params_txt(fixture_dir, listing, params, form):
    assert len(listing) == 51
    assert openpi.param_metadata(fixture_dir / form / "params") == listing
    read = {p: (tuple(x.shape), np.dtype(x.dtype)) for p, x in openpi.flatten(params).items()}
    assert read == listing
    assert sum(int(np.prod(shape)) for shape, _ in listing.values()) == 616720


def test_read_casts_each_leaf_to_the_requested_dtype(fixture_dir, params, params_bf16):
    for path, leaf in openpi.flatten(params_bf16).items():
        assert leaf.dtype == jnp.bfloat16, path
        expected = np.asarray(openpi.flatten(params)[path]).astype(ml_dtypes.bfloat16)
        np.testing.assert_array_equal(bits(leaf), bits(expected), err_msg=path)
    host = openpi.read_params(
        fixture_dir / "checkpoint" / "params", "bfloat16", restore_type=np.ndarray, progress=False
    )
    assert all(type(leaf) is np.ndarray for leaf in jax.tree.leaves(host))
    assert_bitwise_equal(host, jax.tree.map(np.asarray, params_bf16))


def test_read_places_leaves_on_the_given_sharding(fixture_dir):
    device = jax.devices()[0]
    single = jax.sharding.SingleDeviceSharding(device)
    read = openpi.read_params(fixture_dir / "checkpoint" / "params", None, single, progress=False)
    flat = openpi.flatten(read)
    assert {leaf.sharding for leaf in flat.values()} == {single}
    per_path = {path: single for path in flat if path != Q_EINSUM}
    with pytest.raises(ValueError, match=f"^no sharding given for {Q_EINSUM}$"):
        openpi.read_params(fixture_dir / "checkpoint" / "params", None, per_path)
    per_path[Q_EINSUM] = single
    read = openpi.read_params(fixture_dir / "checkpoint" / "params", None, openpi.unflatten(per_path))
    assert {leaf.sharding for leaf in jax.tree.leaves(read)} == {single}
    with pytest.raises(ValueError, match="sharding applies to restore_type=jax.Array only"):
        openpi.read_params(fixture_dir / "checkpoint" / "params", None, single, np.ndarray)


def test_iter_params_streams_sorted_leaves(fixture_dir, params, listing):
    params_dir = fixture_dir / "checkpoint_pure_dict" / "params"
    streamed = list(openpi.iter_params(params_dir, restore_type=np.ndarray))
    assert [path for path, _ in streamed] == sorted(listing)
    flat = openpi.flatten(params)
    for path, array in streamed:
        np.testing.assert_array_equal(bits(array), bits(flat[path]), err_msg=path)

    subset = ["action_out_proj/bias", Q_EINSUM]
    got = dict(openpi.iter_params(params_dir, jnp.bfloat16, paths=subset))
    assert sorted(got) == sorted(subset) and got[Q_EINSUM].dtype == jnp.bfloat16
    with pytest.raises(CheckpointMismatchError, match="no stored parameter state_proj/kernel"):
        list(openpi.iter_params(params_dir, paths=["state_proj/kernel"]))


def test_read_checkpoint_returns_config_params_and_norm_stats(fixture_dir, params_bf16):
    config, read, norm_stats = openpi.read_checkpoint(
        fixture_dir / "checkpoint", jnp.bfloat16, action_horizon=10, max_token_len=48
    )
    assert config == fixture_config()
    assert_bitwise_equal(read, params_bf16)
    assert list(norm_stats) == [ASSET_ID]
    expected = load_norm_stats(fixture_dir / "checkpoint" / "assets" / ASSET_ID / "norm_stats.json")
    assert sorted(norm_stats[ASSET_ID]) == sorted(expected) == ["actions", "state"]
    for key in expected:
        assert norm_stats[ASSET_ID][key].equals(expected[key])


def test_list_assets_finds_nested_asset_ids(tmp_path):
    for asset_id in ("droid", "physical-intelligence/libero"):
        (tmp_path / "assets" / asset_id).mkdir(parents=True)
        (tmp_path / "assets" / asset_id / "norm_stats.json").write_text("{}")
    assert openpi.list_assets(tmp_path) == {
        "droid": tmp_path / "assets" / "droid" / "norm_stats.json",
        "physical-intelligence/libero": tmp_path
        / "assets/physical-intelligence/libero/norm_stats.json",
    }
    assert openpi.list_assets(tmp_path / "nothing") == {}


# ----------------------------------------------------------------------------------------------
# Model kind and sizes
# ----------------------------------------------------------------------------------------------


def test_infer_config_on_the_fixture(fixture_dir, listing, params):
    params_dir = fixture_dir / "checkpoint" / "params"
    assert openpi.infer_config(params_dir, action_horizon=10, max_token_len=48) == fixture_config()
    # The same from the loaded tree and from the metadata listing.
    assert openpi.infer_config(params, action_horizon=10, max_token_len=48) == fixture_config()
    # Without overrides openpi's defaults apply to what the weights do not fix.
    default = openpi.infer_config(listing)
    assert (default.action_horizon, default.max_token_len, default.dtype) == (50, 200, "bfloat16")
    assert default == fixture_config(action_horizon=50, max_token_len=200)


def test_infer_config_at_openpi_real_sizes(fixture_dir):
    debug, production = reference_listings(fixture_dir)
    assert len(debug) == len(production) == 51
    assert sum(int(np.prod(s)) for s, _ in production.values()) == 3353433872

    inferred = openpi.infer_config(as_structs(production))
    assert inferred == Pi0Config.from_variants("gemma_2b", "gemma_300m", "So400m/14", pi05=True)
    assert (inferred.vocab_size, inferred.action_dim, inferred.max_token_len) == (257152, 32, 200)
    assert inferred.vision.num_patches == 256 and inferred.vision.head_dim == 72

    inferred = openpi.infer_config(as_structs(debug), action_horizon=10, max_token_len=48)
    assert inferred == Pi0Config.from_variants(
        "dummy", "dummy", "So400m/14", pi05=True, action_horizon=10, max_token_len=48
    )


def test_infer_config_recognises_pi0(params):
    pi0 = to_pi0(openpi.flatten(params))
    config = openpi.infer_config(pi0)
    assert config.pi05 is False and config.max_token_len == 48
    assert config == fixture_config(pi05=False, action_horizon=50, max_token_len=48)
    assert openpi.model_kind(pi0) is False and openpi.model_kind(params) is True
    both = {**openpi.flatten(params), "state_proj/kernel": np.zeros((32, 64), np.float32)}
    with pytest.raises(CheckpointError, match="cannot tell pi0 from pi0.5: found both"):
        openpi.model_kind(both)


@pytest.mark.parametrize(
    "config",
    [
        fixture_config(pi05=False, max_token_len=48, action_horizon=50),
        fixture_config(offset_conditioning=True, max_token_len=200, action_horizon=50),
        fixture_config(pi05=False, offset_conditioning=True, max_token_len=48, action_horizon=50),
        Pi0Config(
            vlm=GemmaConfig(96, depth=2, mlp_dim=192, num_heads=4, num_kv_heads=2, head_dim=24),
            expert=GemmaConfig(48, depth=2, mlp_dim=64, num_heads=4, num_kv_heads=2, head_dim=24),
            vision=SiglipConfig(width=32, depth=1, mlp_dim=64, num_heads=2, patch_size=16),
            vocab_size=512,
            action_dim=7,
        ),
    ],
    ids=["pi0", "pi05-offset", "pi0-offset", "custom"],
)
def test_infer_config_inverts_the_models_parameter_tree(config):
    assert openpi.infer_config(param_shapes(config)) == config


def test_infer_config_rejects_inconsistent_sizes(listing):
    shallow_expert = {**listing, "PaliGemma/llm/layers/attn/q_einsum_1/w": ((3, 8, 64, 16), None)}
    message = "inconsistent sizes in the parameter tree: the VLM and the action expert must share"
    with pytest.raises(CheckpointMismatchError, match=message):
        openpi.infer_config(shallow_expert)


def test_infer_config_overrides_must_agree_with_the_weights(listing):
    with pytest.raises(CheckpointError, match="holds a pi0.5 model .* but a pi0 model was asked"):
        openpi.infer_config(listing, pi05=False)
    message = "vocab_size: asked for 257152, the checkpoint's weights give 1024"
    with pytest.raises(CheckpointMismatchError, match=message):
        openpi.infer_config(listing, vocab_size=257152)
    with pytest.raises(TypeError, match="unknown Pi0Config field 'horizon'"):
        openpi.infer_config(listing, horizon=10)
    assert openpi.infer_config(listing, vocab_size=1024, pi05=True).vocab_size == 1024


def test_infer_config_names_a_missing_or_misshaped_size_leaf(listing):
    missing = {path: entry for path, entry in listing.items() if path != Q_EINSUM}
    with pytest.raises(CheckpointMismatchError, match=f"^{Q_EINSUM}: missing from the parameter"):
        openpi.infer_config(missing)
    flat = {**listing, Q_EINSUM: ((4, 8, 64), np.dtype("float32"))}
    message = f"{Q_EINSUM}: expected rank 4, found shape (4, 8, 64)"
    with pytest.raises(CheckpointMismatchError, match=re.escape(message)):
        openpi.infer_config(flat)


def test_check_params_accepts_the_matching_tree(params, listing):
    expected = as_structs(listing)
    assert openpi.check_params(params, expected) is None
    assert openpi.check_params(openpi.flatten(params), expected) is None


def test_check_params_names_path_and_both_shapes(params, fixture_dir):
    production = as_structs(reference_listings(fixture_dir)[1])
    wrong = openpi.flatten(production)
    wrong[Q_EINSUM] = jax.ShapeDtypeStruct((18, 8, 1024, 256), jnp.float32)
    with pytest.raises(CheckpointMismatchError) as raised:
        openpi.check_params(wrong, production)
    assert str(raised.value) == f"{Q_EINSUM}: expected (18, 8, 2048, 256), found (18, 8, 1024, 256)"

    with pytest.raises(CheckpointMismatchError) as raised:
        openpi.check_params(params, production)
    lines = str(raised.value).splitlines()
    assert len(lines) == 50  # every leaf but action_out_proj/bias (32,) differs in size
    assert not any(line.startswith("action_out_proj/bias") for line in lines)
    embedding = "PaliGemma/llm/embedder/input_embedding"
    assert f"{embedding}: expected (257152, 2048), found (1024, 64)" in lines


def test_check_params_reports_missing_and_extra_paths(params, listing):
    expected = as_structs(listing)
    flat = openpi.flatten(params)
    trimmed = {p: v for p, v in flat.items() if p != "action_out_proj/bias"}
    message = "^action_out_proj/bias: missing from the checkpoint$"
    with pytest.raises(CheckpointMismatchError, match=message):
        openpi.check_params(trimmed, expected)
    lora = "PaliGemma/llm/layers/attn/q_einsum/lora_a"
    extra = {**flat, lora: np.zeros((4, 8, 64, 2), np.float32)}
    with pytest.raises(CheckpointMismatchError, match=f"^{lora}: not a parameter of the model$"):
        openpi.check_params(extra, expected)
    assert openpi.check_params(extra, expected, allow_extra=True) is None


def test_check_params_rejects_the_other_model_kind(params, listing):
    with pytest.raises(CheckpointError) as raised:
        openpi.check_params(to_pi0(openpi.flatten(params)), as_structs(listing))
    assert str(raised.value) == (
        "the checkpoint holds a pi0 model (it has state_proj/kernel, action_time_mlp_in/kernel), "
        "but a pi0.5 model was asked for"
    )
    assert not isinstance(raised.value, CheckpointMismatchError)


# ----------------------------------------------------------------------------------------------
# Writing
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_write_read_round_trip_is_bitwise(tmp_path, params, params_bf16, dtype):
    tree = params if dtype == jnp.float32 else params_bf16
    written = openpi.write_params(tmp_path / "params", tree)
    assert written == tmp_path / "params"
    assert_bitwise_equal(openpi.read_params(written, progress=False), tree)
    host = jax.tree.map(np.asarray, tree)
    openpi.write_params(tmp_path / "host_params", host)
    read = openpi.read_params(tmp_path / "host_params", restore_type=np.ndarray, progress=False)
    assert_bitwise_equal(read, host)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["host_params", "params"]


def test_write_splits_large_leaves_into_bounded_chunks(tmp_path, params, monkeypatch):
    monkeypatch.setattr(openpi, "WRITE_CHUNK_BYTES", 4096)
    dest = openpi.write_params(tmp_path / "params", params)
    stored = openpi.flatten(ocp.PyTreeCheckpointHandler().metadata(dest).tree["params"])
    embedding = stored["PaliGemma/llm/embedder/input_embedding"]
    assert embedding.shape == (1024, 64)
    for path, leaf in stored.items():
        chunk = leaf.storage.chunk_shape
        assert int(np.prod(chunk)) * leaf.dtype.itemsize <= 4096, (path, chunk)
    assert_bitwise_equal(openpi.read_params(dest, progress=False), params)


def test_written_checkpoint_has_the_layout_openpi_restores(tmp_path, fixture_dir, params, listing):
    _, _, norm_stats = openpi.read_checkpoint(fixture_dir / "checkpoint")
    source = fixture_dir / "checkpoint" / "assets" / ASSET_ID / "norm_stats.json"
    assets = {ASSET_ID: norm_stats[ASSET_ID], "physical-intelligence/libero": source}
    ckpt = openpi.write_checkpoint(tmp_path / "ckpt", params, assets)
    assert sorted(p.name for p in ckpt.iterdir()) == ["assets", "params"]
    params_dir = ckpt / "params"
    for name in ("_METADATA", "manifest.ocdbt", "_sharding"):
        assert (params_dir / name).is_file(), name
    assert (params_dir / "ocdbt.process_0").is_dir()
    assert not list(params_dir.rglob("zarr.json"))  # zarr v2 metadata, as openpi writes

    # openpi's restore_params reads metadata()["params"]: keys params/<path>, no `value` level.
    stored = ocp.PyTreeCheckpointer().metadata(params_dir).item_metadata.tree
    assert list(stored) == ["params"]
    stored_listing = {
        path: (tuple(leaf.shape), np.dtype(leaf.dtype))
        for path, leaf in openpi.flatten(stored["params"]).items()
    }
    assert stored_listing == listing

    copied = ckpt / "assets/physical-intelligence/libero/norm_stats.json"
    assert copied.read_bytes() == source.read_bytes()
    config, read, read_stats = openpi.read_checkpoint(ckpt, action_horizon=10, max_token_len=48)
    assert config == fixture_config()
    assert_bitwise_equal(read, params)
    assert sorted(read_stats) == [ASSET_ID, "physical-intelligence/libero"]
    for key in ("state", "actions"):
        assert read_stats[ASSET_ID][key].equals(norm_stats[ASSET_ID][key])
        assert read_stats["physical-intelligence/libero"][key].equals(norm_stats[ASSET_ID][key])


# ----------------------------------------------------------------------------------------------
# Errors: each clear, each writing nothing
# ----------------------------------------------------------------------------------------------


def test_missing_params_directory(tmp_path):
    (tmp_path / "assets").mkdir()
    with pytest.raises(CheckpointError, match=f"^{re.escape(str(tmp_path))}: no params/ directory"):
        openpi.read_checkpoint(tmp_path)
    message = f"^{re.escape(str(tmp_path / 'params'))}: no such params directory$"
    with pytest.raises(CheckpointError, match=message):
        openpi.read_params(tmp_path / "params")
    (tmp_path / "params").mkdir()
    message = "not an orbax PyTree checkpoint \\(no _METADATA file\\)"
    with pytest.raises(CheckpointError, match=message):
        openpi.param_metadata(tmp_path / "params")
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["assets", "params"]


def test_truncated_data_file_names_the_parameter(tmp_path, fixture_dir):
    params_dir = writable_copy(fixture_dir / "checkpoint" / "params", tmp_path / "params")
    data = max((params_dir / "ocdbt.process_0" / "d").iterdir(), key=lambda f: f.stat().st_size)
    with open(data, "r+b") as file:
        file.truncate(data.stat().st_size // 2)
    before = tree_digest(tmp_path)
    with pytest.raises(CheckpointError) as raised:
        openpi.read_params(params_dir, progress=False)
    message = str(raised.value)
    assert message.startswith(f"{params_dir}: cannot read parameter PaliGemma/")
    assert "OUT_OF_RANGE" in message
    assert tree_digest(tmp_path) == before


def test_corrupted_metadata_names_the_file(tmp_path, fixture_dir):
    params_dir = writable_copy(fixture_dir / "checkpoint_pure_dict" / "params", tmp_path / "params")
    metadata = params_dir / "_METADATA"
    metadata.write_bytes(metadata.read_bytes()[:1000])
    before = tree_digest(tmp_path)
    message = f"^{re.escape(str(params_dir))}: cannot read the checkpoint metadata \\(_METADATA"
    with pytest.raises(CheckpointError, match=message):
        openpi.param_metadata(params_dir)
    assert tree_digest(tmp_path) == before


def test_other_model_kind_on_disk(tmp_path, params):
    (tmp_path / "ckpt").mkdir()
    pi0 = openpi.unflatten(to_pi0(openpi.flatten(params)))
    pi0_dir = openpi.write_params(tmp_path / "ckpt" / "params", pi0)
    with pytest.raises(CheckpointError, match="holds a pi0 model .* but a pi0.5 model was asked"):
        openpi.read_checkpoint(tmp_path / "ckpt", pi05=True)
    assert openpi.read_checkpoint(tmp_path / "ckpt")[0].pi05 is False
    assert openpi.param_metadata(pi0_dir)["state_proj/kernel"] == ((32, 64), np.dtype("float32"))


def test_read_checkpoint_checks_shapes_before_reading(tmp_path, params, monkeypatch):
    vec = "PaliGemma/llm/layers/attn/attn_vec_einsum/w"
    flat = {**openpi.flatten(params), vec: np.zeros((4, 8, 16, 32), np.float32)}
    openpi.write_checkpoint(tmp_path / "ckpt", openpi.unflatten(flat), {})

    def no_reading(*args, **kwargs):
        raise AssertionError("weights were read before the shape check")

    monkeypatch.setattr(openpi, "iter_params", no_reading)
    with pytest.raises(CheckpointMismatchError) as raised:
        openpi.read_checkpoint(tmp_path / "ckpt")
    assert str(raised.value) == f"{vec}: expected (4, 8, 16, 64), found (4, 8, 16, 32)"


def test_existing_destination_is_kept_unless_overwrite(tmp_path, params, params_bf16):
    dest = openpi.write_params(tmp_path / "params", params)
    before = tree_digest(dest)
    message = f"^{re.escape(str(dest))}: already exists \\(pass overwrite=True"
    with pytest.raises(CheckpointError, match=message):
        openpi.write_params(dest, params_bf16)
    assert tree_digest(dest) == before
    openpi.write_params(dest, params_bf16, overwrite=True)
    assert_bitwise_equal(openpi.read_params(dest, progress=False), params_bf16)
    assert [p.name for p in tmp_path.iterdir()] == ["params"]


def failing_midway(flat: dict, fail_at: str) -> dict:
    """`flat` as LazyLeafs whose load of `fail_at` raises OSError('disk full')."""

    def leaf(path, array):
        def load():
            if path == fail_at:
                raise OSError("disk full")
            return np.asarray(array)

        return openpi.LazyLeaf(array.shape, np.dtype(array.dtype), load)

    return openpi.unflatten({path: leaf(path, array) for path, array in flat.items()})


def test_failed_write_leaves_nothing_behind(tmp_path, params):
    dest = openpi.write_params(tmp_path / "params", params)
    before = tree_digest(dest)
    flat = openpi.flatten(params)
    broken = failing_midway(flat, fail_at=sorted(flat)[len(flat) // 2])
    with pytest.raises(OSError, match="disk full"):
        openpi.write_params(dest, broken, overwrite=True)
    with pytest.raises(OSError, match="disk full"):
        openpi.write_checkpoint(tmp_path / "ckpt", broken, {})
    assert tree_digest(dest) == before
    assert [p.name for p in tmp_path.iterdir()] == ["params"]


def test_lazy_leaves_are_stored_one_at_a_time_in_path_order(tmp_path, params, capsys):
    flat = {path: np.asarray(leaf) for path, leaf in openpi.flatten(params).items()}
    order, loaded, alive_at_load = [], [], []

    def leaf(path, array):
        def load():
            order.append(path)
            alive_at_load.append(sum(ref() is not None for ref in loaded))
            copy = array.copy()
            loaded.append(weakref.ref(copy))
            return copy

        return openpi.LazyLeaf(array.shape, array.dtype, load)

    lazy = openpi.unflatten({path: leaf(path, array) for path, array in flat.items()})
    dest = openpi.write_params(tmp_path / "lazy", lazy, progress=True)
    assert "writing params: 100%" in capsys.readouterr().err
    assert order == sorted(flat) and len(order) == 51
    assert alive_at_load == [0] * 51
    assert all(ref() is None for ref in loaded)
    read = openpi.read_params(dest, restore_type=np.ndarray, progress=False)
    assert_bitwise_equal(read, openpi.unflatten(flat))

    # Stored exactly as orbax stores the numpy tree, which openpi's restore_params reads.
    ocp.PyTreeCheckpointer().save(tmp_path / "orbax", {"params": openpi.unflatten(flat)})
    ours = json.loads((dest / "_METADATA").read_text())
    assert ours == json.loads((tmp_path / "orbax" / "_METADATA").read_text())
    assert {leaf["value_metadata"]["value_type"] for leaf in ours["tree_metadata"].values()} == {
        "np.ndarray"
    }


def test_lazy_leaf_that_breaks_its_declaration_is_refused(tmp_path, params):
    flat = {path: np.asarray(leaf) for path, leaf in openpi.flatten(params).items()}
    wrong = flat[Q_EINSUM][:, :, :, :8]
    flat[Q_EINSUM] = openpi.LazyLeaf(flat[Q_EINSUM].shape, flat[Q_EINSUM].dtype, lambda: wrong)
    message = (
        f"^{Q_EINSUM}: LazyLeaf declared \\(4, 8, 64, 16\\) float32, "
        "load returned \\(4, 8, 64, 8\\) float32$"
    )
    with pytest.raises(CheckpointMismatchError, match=message):
        openpi.write_params(tmp_path / "params", openpi.unflatten(flat))
    assert list(tmp_path.iterdir()) == []


def test_bad_inputs_to_the_writers_write_nothing(tmp_path, params):
    message = "^action_in_proj/bias: expected a jax.Array, numpy array or LazyLeaf, got list$"
    with pytest.raises(TypeError, match=message):
        openpi.write_params(tmp_path / "params", {**params, "action_in_proj": {"bias": [0.0]}})
    with pytest.raises(ValueError, match="asset id '../up': must be a relative path"):
        openpi.write_checkpoint(tmp_path / "ckpt", params, {"../up": {}})
    message = "no_such.json: no such norm stats file \\(asset 'droid'\\)"
    with pytest.raises(NormStatsError, match=message):
        openpi.write_checkpoint(tmp_path / "ckpt", params, {"droid": tmp_path / "no_such.json"})
    with pytest.raises(CheckpointError, match="parent directory does not exist"):
        openpi.write_params(tmp_path / "a" / "b" / "params", params)
    assert list(tmp_path.iterdir()) == []
