"""Tests of ravel_jax/checkpoints/pytorch.py and the ravel-convert program (convert/cli.py)."""

import json
import math
import pathlib
import re
import weakref

import ml_dtypes
import numpy as np
import pytest
import safetensors.numpy

from convert import cli
from ravel_jax.checkpoints import openpi, pytorch
from ravel_jax.checkpoints.safetensors_io import SafetensorsReader
from ravel_jax.checkpoints.training_record import TrainingRecord, read_training_record, write_training_record
from ravel_jax.errors import CheckpointError, CheckpointMismatchError

FIXTURE_HEADS = pytorch.HeadLayout(head_dim=16, vision_heads=3, source="fixture sizes")
EXPERT_LM_HEAD = pytorch.EXPERT_LM_HEAD


def _bits(array: np.ndarray) -> np.ndarray:
    """The raw bits of an array, so that comparisons are bitwise (NaN payloads included)."""
    return np.ascontiguousarray(array).view(f"u{array.dtype.itemsize}")


def _read_flat(ckpt: pathlib.Path) -> dict[str, np.ndarray]:
    return dict(openpi.iter_params(ckpt / "params", restore_type=np.ndarray))


def _assert_trees_bitwise_equal(got: dict, want: dict) -> None:
    assert sorted(got) == sorted(want)
    for path in want:
        assert got[path].dtype == want[path].dtype, path
        assert got[path].shape == want[path].shape, path
        assert np.array_equal(_bits(got[path]), _bits(want[path])), path


@pytest.fixture(scope="session")
def fixture_ckpt(fixture_dir) -> pathlib.Path:
    return fixture_dir / "checkpoint"


@pytest.fixture(scope="session")
def fixture_params(fixture_ckpt) -> dict[str, np.ndarray]:
    return _read_flat(fixture_ckpt)


@pytest.fixture(scope="session")
def exported(fixture_ckpt, tmp_path_factory) -> pathlib.Path:
    return pytorch.export_checkpoint(fixture_ckpt, tmp_path_factory.mktemp("export") / "pt", progress=False)


def _write_ckpt(path: pathlib.Path, flat: dict, fixture_ckpt: pathlib.Path) -> pathlib.Path:
    return openpi.write_checkpoint(path, openpi.unflatten(flat), openpi.list_assets(fixture_ckpt))


def _save_torch(directory: pathlib.Path, tensors: dict, metadata: dict | None = None) -> pathlib.Path:
    directory.mkdir(parents=True)
    safetensors.numpy.save_file(tensors, str(directory / "model.safetensors"), metadata=metadata)
    return directory


def _torch_tensors(directory: pathlib.Path) -> tuple[dict, dict]:
    with SafetensorsReader(directory / "model.safetensors") as reader:
        return {name: reader.read(name) for name in reader.tensors}, reader.metadata


# ----------------------------------------------------------------------------------------------
# Against files that openpi's own converter wrote
# ----------------------------------------------------------------------------------------------


def test_export_equals_openpi_converter_output_tensor_for_tensor(exported, fixture_dir):
    ours, _ = _torch_tensors(exported)
    with SafetensorsReader(fixture_dir / "pytorch" / "model.safetensors") as reference:
        theirs = {name: reference.read(name) for name in reference.tensors}
    # openpi's file drops the tied embed_tokens name (kept as lm_head) and holds a randomly
    # initialised expert lm_head, which has no JAX counterpart; ours is zeros of that shape.
    assert set(ours) - set(theirs) == {pytorch.EMBED_TOKENS}
    assert set(theirs) - set(ours) == set()
    compared = 0
    for name, tensor in theirs.items():
        if name == EXPERT_LM_HEAD:
            continue
        assert ours[name].dtype == tensor.dtype and ours[name].shape == tensor.shape, name
        assert np.array_equal(_bits(ours[name]), _bits(tensor)), name
        compared += 1
    assert compared == 131
    assert np.array_equal(ours[pytorch.EMBED_TOKENS], theirs[pytorch.PALIGEMMA_LM_HEAD])
    assert ours[EXPERT_LM_HEAD].shape == theirs[EXPERT_LM_HEAD].shape == (1024, 64)
    assert not ours[EXPERT_LM_HEAD].any()


def test_export_is_read_identically_by_the_safetensors_library(exported):
    ours, metadata = _torch_tensors(exported)
    library = safetensors.numpy.load_file(str(exported / "model.safetensors"))
    assert sorted(library) == sorted(ours)
    for name in ours:
        assert np.array_equal(library[name], ours[name]), name
    assert metadata["format"] == "pt"
    recorded = pytorch.config_from_json(metadata[pytorch.RAVEL_CONFIG_KEY], "test")
    assert (recorded.vlm.head_dim, recorded.vision.num_heads, recorded.vocab_size) == (16, 3, 1024)
    assert json.loads((exported / "config.json").read_text()) == {
        "action_dim": 32,
        "action_horizon": 50,
        "precision": "float32",
        "paligemma_variant": "dummy",
        "action_expert_variant": "dummy",
    }


def test_import_of_openpi_converter_output_equals_fixture_params(fixture_dir, fixture_params, tmp_path):
    # openpi's file has no embed_tokens: the embedding comes from lm_head.
    out = pytorch.import_checkpoint(
        fixture_dir / "pytorch", tmp_path / "jax", heads=FIXTURE_HEADS, progress=False
    )
    _assert_trees_bitwise_equal(_read_flat(out), fixture_params)


# ----------------------------------------------------------------------------------------------
# Round trips JAX -> PyTorch -> JAX
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
@pytest.mark.parametrize("lerobot", [False, True])
def test_round_trip_of_fixture_is_bitwise(dtype, lerobot, fixture_ckpt, fixture_params, tmp_path):
    source = {path: leaf.astype(dtype) for path, leaf in fixture_params.items()}
    ckpt = _write_ckpt(tmp_path / "source", source, fixture_ckpt)
    pt = pytorch.export_checkpoint(ckpt, tmp_path / "pt", lerobot=lerobot, progress=False)
    tensors, _ = _torch_tensors(pt)
    assert all(name.startswith("model.") == lerobot for name in tensors)
    assert {t.dtype for t in tensors.values()} == {np.dtype(dtype)}
    back = pytorch.import_checkpoint(pt, tmp_path / "back", progress=False)
    _assert_trees_bitwise_equal(_read_flat(back), source)
    stats = "assets/fixture_droid_like/norm_stats.json"
    assert (back / stats).read_bytes() == (pt / stats).read_bytes() == (fixture_ckpt / stats).read_bytes()


def test_import_assembles_one_leaf_at_a_time(exported, fixture_params, tmp_path, monkeypatch):
    """Each JAX leaf is built only after the previous one is stored and released."""
    assemble = pytorch.TensorMap.to_jax
    built, alive_at_build = [], []

    def to_jax(self, read):
        alive_at_build.append(sum(ref() is not None for ref in built))
        leaf = assemble(self, read)
        built.append(weakref.ref(leaf))
        return leaf

    monkeypatch.setattr(pytorch.TensorMap, "to_jax", to_jax)
    back = pytorch.import_checkpoint(exported, tmp_path / "back", progress=False)
    assert alive_at_build == [0] * len(fixture_params) == [0] * 51
    _assert_trees_bitwise_equal(_read_flat(back), fixture_params)


def test_export_dtype_casts_every_tensor(fixture_ckpt, fixture_params, tmp_path):
    pt = pytorch.export_checkpoint(fixture_ckpt, tmp_path / "pt", dtype="bfloat16", progress=False)
    tensors, _ = _torch_tensors(pt)
    assert {t.dtype for t in tensors.values()} == {np.dtype(ml_dtypes.bfloat16)}
    assert json.loads((pt / "config.json").read_text())["precision"] == "bfloat16"
    back = _read_flat(pytorch.import_checkpoint(pt, tmp_path / "back", progress=False))
    _assert_trees_bitwise_equal(back, {p: v.astype(ml_dtypes.bfloat16) for p, v in fixture_params.items()})


def _production_shapes(fixture_dir) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """openpi's full-size pi0.5 tree (gemma_2b + gemma_300m + So400m), from openpi's eval_shape."""
    text = (fixture_dir / "params_openpi_reference_sizes.txt").read_text()
    section = text.split("## production size")[1]
    shapes = {}
    for line in section.splitlines():
        match = re.fullmatch(r"(\S+)\t\(([\d, ]*)\)\tfloat32", line)
        if match:
            shapes[match[1]] = (tuple(int(d) for d in match[2].split(",") if d.strip()), np.dtype(np.float32))
    return shapes


def test_full_size_pi05_plan_matches_lerobot_state_dict(fixture_dir):
    """At openpi's full pi0.5 sizes the export has LeRobot's 813 tensors and shapes, and the
    import plan gives back every JAX shape."""
    metadata = _production_shapes(fixture_dir)
    assert sum(math.prod(s) for s, _ in metadata.values()) == 3_353_433_872
    entries = pytorch.plan_export(metadata).entries(lambda path: np.dtype(np.float32))
    # LeRobot's full PI05Pytorch state dict: 813 tensors, 4.143 B parameters with both lm_heads.
    assert len(entries) == 813
    assert sum(math.prod(shape) for _, _, shape in entries) == 3_353_433_872 + 257152 * (2048 + 1024)
    torch_shapes = {name: shape for name, _, shape in entries}
    layer = "paligemma_with_expert.{}.layers.17.self_attn.{}_proj.weight"
    lm, expert = "paligemma.model.language_model", "gemma_expert.model"
    assert torch_shapes[layer.format(lm, "q")] == torch_shapes[layer.format(lm, "o")] == (2048, 2048)
    assert torch_shapes[layer.format(lm, "k")] == (256, 2048)
    assert torch_shapes[layer.format(expert, "v")] == (256, 1024)
    assert torch_shapes[layer.format(expert, "q")] == (2048, 1024)
    assert torch_shapes[layer.format(expert, "o")] == (1024, 2048)
    assert torch_shapes[f"{pytorch._EXPERT}.layers.0.input_layernorm.dense.weight"] == (3072, 1024)
    assert torch_shapes[f"{pytorch._VISION}.encoder.layers.26.self_attn.q_proj.weight"] == (1152, 1152)
    plan = pytorch.plan_import({n: (s, d) for n, d, s in entries}, pytorch.HeadLayout(256, 16, "full size"))
    assert {m.jax_path: m.jax_shape for m in plan} == {p: s for p, (s, _) in metadata.items()}


@pytest.mark.parametrize("dtype", [np.float32, ml_dtypes.bfloat16])
def test_full_size_pi05_round_trip_is_bitwise(dtype, fixture_dir):
    """Every leaf of a random pi0.5 tree at full per-layer shapes (gemma_2b, gemma_300m, So400m),
    random bits in `dtype`, through the maps and back, one leaf in memory at a time. To fit the
    test budget, stacked leaves keep one layer (each layer maps on its own, as the fixture's 2
    and 4 layer round trips show) and the embedding keeps 8192 of its 257152 rows (an identity
    map); benchmarks/bench_convert.py converts the whole tree through files."""
    metadata = {}
    for path, (shape, _) in _production_shapes(fixture_dir).items():
        if pytorch._RULES_BY_PATH[path].stacked:
            shape = (1, *shape[1:])
        if path == pytorch._EMBEDDING:
            shape = (8192, shape[1])
        metadata[path] = (shape, np.dtype(dtype))
    plan = pytorch.plan_export(metadata)
    entries = plan.entries(lambda path: np.dtype(dtype))
    maps = {m.jax_path: m for m in pytorch.plan_import({n: (s, d) for n, d, s in entries}, pytorch.HeadLayout(256, 16, "full size"))}
    rng = np.random.default_rng(0)
    for m in plan.maps:
        leaf = np.frombuffer(rng.bytes(math.prod(m.jax_shape) * np.dtype(dtype).itemsize), dtype).reshape(m.jax_shape)
        tensors = {name: np.ascontiguousarray(t) for name, t in m.to_torch(leaf)}
        back = maps[m.jax_path].to_jax(tensors.__getitem__)
        assert back.dtype == leaf.dtype and np.array_equal(_bits(back), _bits(leaf)), m.jax_path
        del leaf, tensors, back


# ----------------------------------------------------------------------------------------------
# The maps compute what the torch layers compute (any head layout)
# ----------------------------------------------------------------------------------------------


def _gemma_tree(rng, depth, width, heads, kv_heads, head_dim, suffix) -> dict[str, np.ndarray]:
    layers = "PaliGemma/llm/layers"
    tree = {f"{layers}/attn/attn_vec_einsum{suffix}/w": rng.standard_normal((depth, heads, head_dim, width))}
    if kv_heads == heads:
        tree[f"{layers}/attn/qkv_einsum{suffix}/w"] = rng.standard_normal((depth, 3, heads, width, head_dim))
    else:
        tree[f"{layers}/attn/q_einsum{suffix}/w"] = rng.standard_normal((depth, heads, width, head_dim))
        tree[f"{layers}/attn/kv_einsum{suffix}/w"] = rng.standard_normal((depth, 2, kv_heads, width, head_dim))
    return tree


@pytest.mark.parametrize(("heads", "kv_heads", "head_dim", "width"), [(8, 1, 16, 64), (4, 2, 24, 40), (2, 2, 8, 12)])
def test_attention_maps_match_torch_projections(heads, kv_heads, head_dim, width):
    """q/k/v/o of the torch layout compute the JAX einsums for N*H != D, GQA and fused qkv."""
    rng = np.random.default_rng(1)
    tree = _gemma_tree(rng, 2, width, heads, kv_heads, head_dim, "")
    metadata = {p: (v.shape, v.dtype) for p, v in tree.items()}
    maps = [pytorch._bind_to_torch(pytorch._RULES_BY_PATH[p], s, "") for p, (s, _) in metadata.items()]
    torch_sd = {name: t for m in maps for name, t in m.to_torch(tree[m.jax_path])}
    x = rng.standard_normal(width)
    attn = f"{pytorch._VLM}.layers.1.self_attn"
    if kv_heads == heads:
        wq, wk, wv = tree["PaliGemma/llm/layers/attn/qkv_einsum/w"][1]
    else:
        wq = tree["PaliGemma/llm/layers/attn/q_einsum/w"][1]
        wk, wv = tree["PaliGemma/llm/layers/attn/kv_einsum/w"][1]
    # HF reshapes projections to [heads, head_dim]; the JAX einsum is BTD,NDH->BTNH.
    np.testing.assert_allclose((torch_sd[f"{attn}.q_proj.weight"] @ x).reshape(heads, head_dim), np.einsum("d,ndh->nh", x, wq), rtol=1e-12)
    np.testing.assert_allclose((torch_sd[f"{attn}.k_proj.weight"] @ x).reshape(kv_heads, head_dim), np.einsum("d,kdh->kh", x, wk), rtol=1e-12)
    np.testing.assert_allclose((torch_sd[f"{attn}.v_proj.weight"] @ x).reshape(kv_heads, head_dim), np.einsum("d,kdh->kh", x, wv), rtol=1e-12)
    o = rng.standard_normal((heads, head_dim))
    wo = tree["PaliGemma/llm/layers/attn/attn_vec_einsum/w"][1]
    np.testing.assert_allclose(torch_sd[f"{attn}.o_proj.weight"] @ o.reshape(-1), np.einsum("nh,nhd->d", o, wo), rtol=1e-12)
    # and back, choosing qkv_einsum exactly when K == N
    shapes = {n: t.shape for n, t in torch_sd.items()}
    layout = pytorch.HeadLayout(head_dim, 1, "test")
    assert pytorch._fused_flag(shapes, layout) == ("fused" if kv_heads == heads else "unfused")
    for rule in pytorch.RULES:
        if rule.jax_path in tree:
            m = pytorch._bind_to_jax(rule, pytorch._layer_names(rule, shapes), shapes, layout, "", {})
            assert np.array_equal(m.to_jax(torch_sd.__getitem__), tree[rule.jax_path])


def test_siglip_maps_match_torch_layers(fixture_params):
    """SigLIP q and out projections and the patch conv compute the flax layers' results."""
    rng = np.random.default_rng(2)
    block = "PaliGemma/img/Transformer/encoderblock/MultiHeadDotProductAttention_0"
    sd = {}
    for path in (f"{block}/query/kernel", f"{block}/query/bias", f"{block}/out/kernel", "PaliGemma/img/embedding/kernel"):
        m = pytorch._bind_to_torch(pytorch._RULES_BY_PATH[path], fixture_params[path].shape, "")
        sd.update({name: t for name, t in m.to_torch(fixture_params[path].astype(np.float64))})
    layer = f"{pytorch._VISION}.encoder.layers.1.self_attn"
    x = rng.standard_normal(48)
    q = np.einsum("d,dnh->nh", x, fixture_params[f"{block}/query/kernel"][1]) + fixture_params[f"{block}/query/bias"][1]
    np.testing.assert_allclose(sd[f"{layer}.q_proj.weight"] @ x + sd[f"{layer}.q_proj.bias"], q.reshape(-1), rtol=1e-10)
    heads = rng.standard_normal((3, 16))
    out = np.einsum("nh,nhd->d", heads, fixture_params[f"{block}/out/kernel"][1])
    np.testing.assert_allclose(sd[f"{layer}.out_proj.weight"] @ heads.reshape(-1), out, rtol=1e-10)
    patch = rng.standard_normal((14, 14, 3))  # HWC
    conv = sd[f"{pytorch._VISION}.embeddings.patch_embedding.weight"]  # OIHW
    np.testing.assert_allclose(
        np.einsum("oihw,hwi->o", conv, patch),
        np.einsum("hwio,hwi->o", fixture_params["PaliGemma/img/embedding/kernel"], patch),
        rtol=1e-10,
    )


# ----------------------------------------------------------------------------------------------
# RAVEL's extensions and extra keys
# ----------------------------------------------------------------------------------------------


def _with_extensions(fixture_params) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(3)
    extra = {
        "offset_mlp_in/kernel": rng.standard_normal((64, 32)),
        "offset_mlp_in/bias": rng.standard_normal(32),
        "offset_mlp_out/kernel": rng.standard_normal((32, 64)),
        "fop/proj/kernel": rng.standard_normal((4, 64, 8)),
        "fop/scale": rng.standard_normal(8),
    }
    return {**fixture_params, **{p: v.astype(np.float32) for p, v in extra.items()}}


def test_extensions_travel_under_ravel_prefix(fixture_ckpt, fixture_params, tmp_path):
    source = _with_extensions(fixture_params)
    ckpt = _write_ckpt(tmp_path / "src", source, fixture_ckpt)
    pt = pytorch.export_checkpoint(ckpt, tmp_path / "pt", progress=False)
    tensors, _ = _torch_tensors(pt)
    assert np.array_equal(tensors["ravel.offset_mlp_in.weight"], source["offset_mlp_in/kernel"].T)
    assert np.array_equal(tensors["ravel.offset_mlp_in.bias"], source["offset_mlp_in/bias"])
    assert np.array_equal(tensors["ravel.fop.proj.kernel"], source["fop/proj/kernel"])
    assert np.array_equal(tensors["ravel.fop.scale"], source["fop/scale"])
    back = pytorch.import_checkpoint(pt, tmp_path / "back", progress=False)
    _assert_trees_bitwise_equal(_read_flat(back), source)
    report = pytorch.inspect_checkpoint(pt)
    assert sorted(report.extensions) == sorted(set(source) - set(fixture_params))


def test_training_record_travels_both_ways(fixture_ckpt, fixture_params, tmp_path):
    """ravel.json (relative dims, slot size, horizon) survives to-pytorch and back, and sets
    config.json's horizon; a contradicting --action-horizon is refused."""
    ckpt = _write_ckpt(tmp_path / "src", fixture_params, fixture_ckpt)
    record = TrainingRecord(10, 48, False, actions_per_slot=2, relative_dims=(True, False))
    write_training_record(ckpt, record)
    pt = pytorch.export_checkpoint(ckpt, tmp_path / "pt", progress=False)
    assert read_training_record(pt) == record
    assert json.loads((pt / "config.json").read_text())["action_horizon"] == 10
    back = pytorch.import_checkpoint(pt, tmp_path / "back", progress=False)
    assert read_training_record(back) == record
    with pytest.raises(CheckpointError, match="action_horizon=50 contradicts .*ravel.json, which records 10"):
        pytorch.export_checkpoint(ckpt, tmp_path / "pt50", action_horizon=50, progress=False)
    assert not (tmp_path / "pt50").exists()


def test_unknown_jax_leaf_is_an_error_unless_kept(fixture_ckpt, fixture_params, tmp_path):
    source = {**fixture_params, "mystery/kernel": np.ones((3, 5), np.float32)}
    ckpt = _write_ckpt(tmp_path / "src", source, fixture_ckpt)
    with pytest.raises(CheckpointError, match=r"1 unknown parameters .*: mystery/kernel; pass keep_extra"):
        pytorch.export_checkpoint(ckpt, tmp_path / "pt", progress=False)
    assert not (tmp_path / "pt").exists()
    pt = pytorch.export_checkpoint(ckpt, tmp_path / "pt", keep_extra=True, progress=False)
    assert _torch_tensors(pt)[0]["mystery.weight"].shape == (5, 3)
    with pytest.raises(CheckpointError, match=r"1 unknown tensors .*: mystery\.weight; pass keep_extra"):
        pytorch.import_checkpoint(pt, tmp_path / "back", progress=False)
    assert not (tmp_path / "back").exists()
    back = pytorch.import_checkpoint(pt, tmp_path / "back", keep_extra=True, progress=False)
    _assert_trees_bitwise_equal(_read_flat(back), source)


def test_generic_rule_refuses_names_it_cannot_invert():
    with pytest.raises(CheckpointError, match=r"fop/weight: a 2-D leaf named 'weight' cannot be mapped"):
        pytorch._generic_to_torch("fop/weight", (2, 3), "ravel.")
    with pytest.raises(CheckpointError, match=r"ravel\.fop\.kernel: a 2-D leaf named 'kernel' cannot be mapped"):
        pytorch._generic_to_jax("ravel.fop.kernel", "fop.kernel", (2, 3))
    with pytest.raises(CheckpointError, match=r"fop/a\.b: a path component is empty or contains '\.'"):
        pytorch._generic_to_torch("fop/a.b", (2,), "ravel.")


# ----------------------------------------------------------------------------------------------
# Bad inputs: a clear error, nothing written
# ----------------------------------------------------------------------------------------------


def _assert_nothing_written(out: pathlib.Path) -> None:
    assert not out.exists()
    assert [p.name for p in out.parent.iterdir() if p.name.startswith(f".{out.name}")] == []


def test_wrong_kind_of_input(exported, fixture_ckpt, fixture_dir, tmp_path):
    out = tmp_path / "out"
    with pytest.raises(CheckpointError, match=r"no params/ directory \(not an openpi checkpoint\)"):
        pytorch.export_checkpoint(exported, out, progress=False)
    with pytest.raises(CheckpointError, match=r"no model\.safetensors \(not a PyTorch checkpoint directory\)"):
        pytorch.import_checkpoint(fixture_ckpt, out, progress=False)
    fake = tmp_path / "fake"
    fake.mkdir()
    (fake / "model.safetensors").write_bytes((fixture_dir / "README.md").read_bytes())
    with pytest.raises(CheckpointError, match=r"model\.safetensors: not a safetensors file \(header length \d+ does not fit"):
        pytorch.import_checkpoint(fake, out, progress=False)
    other = _save_torch(tmp_path / "other", {"encoder.weight": np.ones((2, 2), np.float32)})
    with pytest.raises(CheckpointError, match=r"not a pi0 / pi0\.5 state dict: expected exactly one of time_mlp_in\.weight"):
        pytorch.import_checkpoint(other, out, heads=FIXTURE_HEADS, progress=False)
    _assert_nothing_written(out)


def test_truncated_safetensors_file_is_refused(exported, tmp_path):
    broken = tmp_path / "broken"
    broken.mkdir()
    data = (exported / "model.safetensors").read_bytes()
    (broken / "model.safetensors").write_bytes(data[:-4])
    with pytest.raises(CheckpointError, match=r"the header describes \d+ bytes, the file has \d+ \(truncated"):
        pytorch.import_checkpoint(broken, tmp_path / "out", progress=False)
    _assert_nothing_written(tmp_path / "out")


def test_missing_keys(exported, fixture_ckpt, fixture_params, tmp_path):
    source = {p: v for p, v in fixture_params.items() if p != "time_mlp_out/bias"}
    ckpt = _write_ckpt(tmp_path / "src", source, fixture_ckpt)
    with pytest.raises(CheckpointMismatchError, match=r"^1 parameters missing from the checkpoint: time_mlp_out/bias$"):
        pytorch.export_checkpoint(ckpt, tmp_path / "out", progress=False)
    tensors, metadata = _torch_tensors(exported)
    gone = f"{pytorch._EXPERT}.layers.2.mlp.up_proj.weight"
    del tensors[gone]
    src = _save_torch(tmp_path / "pt", tensors, metadata)
    with pytest.raises(CheckpointMismatchError, match=rf"^1 tensors missing from the state dict: {re.escape(gone)}$"):
        pytorch.import_checkpoint(src, tmp_path / "out", progress=False)
    _assert_nothing_written(tmp_path / "out")


def test_mismatched_sizes(exported, fixture_ckpt, fixture_params, tmp_path):
    tensors, metadata = _torch_tensors(exported)
    name = f"{pytorch._VLM}.layers.1.self_attn.q_proj.weight"
    tensors[name] = np.zeros((96, 64), np.float32)
    src = _save_torch(tmp_path / "pt", tensors, metadata)
    first = name.replace("layers.1", "layers.0")
    with pytest.raises(CheckpointMismatchError, match=rf"{re.escape(name)}: expected \(128, 64\) like {re.escape(first)}, found \(96, 64\)"):
        pytorch.import_checkpoint(src, tmp_path / "out", progress=False)
    wrong_heads = pytorch.HeadLayout(head_dim=24, vision_heads=3, source="--head-dim 24")
    with pytest.raises(CheckpointMismatchError, match=r"q_proj\.weight: 128 rows do not split into heads of head_dim 24 \(--head-dim 24\)"):
        pytorch.import_checkpoint(exported, tmp_path / "out", heads=wrong_heads, progress=False)
    source = {**fixture_params, "action_in_proj/kernel": np.ones((32, 64, 1), np.float32)}
    ckpt = _write_ckpt(tmp_path / "src", source, fixture_ckpt)
    with pytest.raises(CheckpointMismatchError, match=r"action_in_proj/kernel: expected rank 2, found shape \(32, 64, 1\)"):
        pytorch.export_checkpoint(ckpt, tmp_path / "out", progress=False)
    _assert_nothing_written(tmp_path / "out")


def test_existing_destination_needs_overwrite(exported, fixture_ckpt, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("old")
    with pytest.raises(CheckpointError, match=r"out: already exists \(pass --overwrite to replace it\)"):
        pytorch.export_checkpoint(fixture_ckpt, out, progress=False)
    with pytest.raises(CheckpointError, match=r"out: already exists \(pass --overwrite to replace it\)"):
        pytorch.import_checkpoint(exported, out, progress=False)
    assert [p.name for p in out.iterdir()] == ["keep.txt"]
    pytorch.export_checkpoint(fixture_ckpt, out, overwrite=True, progress=False)
    assert sorted(p.name for p in out.iterdir()) == ["assets", "config.json", "model.safetensors"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


# ----------------------------------------------------------------------------------------------
# The program
# ----------------------------------------------------------------------------------------------


def test_cli_converts_both_ways_and_inspects(fixture_ckpt, fixture_params, tmp_path, capsys):
    pt, back = tmp_path / "pt", tmp_path / "back"
    assert cli.main(["to-pytorch", str(fixture_ckpt), str(pt), "--lerobot", "--action-horizon", "10", "--quiet"]) == 0
    config_json = json.loads((pt / "config.json").read_text())
    assert (config_json["type"], config_json["chunk_size"], config_json["max_action_dim"]) == ("pi05", 10, 32)
    assert cli.main(["to-openpi", str(pt), str(back), "--quiet"]) == 0
    _assert_trees_bitwise_equal(_read_flat(back), fixture_params)
    capsys.readouterr()
    assert cli.main(["inspect", str(pt)]) == 0
    text = capsys.readouterr().out
    assert "format:      LeRobot PI05Policy (model. prefix) safetensors" in text
    assert "parameters:  616,720 (133 stored tensors; dtypes float32)" in text
    assert "vlm:         width 64, depth 4, mlp 128, heads 8, kv heads 1, head_dim 16" in text
    assert "vision:      width 48, depth 2, mlp 96, heads 3, patch 14, image 224" in text
    assert "horizon:     10, max_token_len 200" in text
    assert cli.main(["inspect", str(back)]) == 0
    text = capsys.readouterr().out
    assert "format:      openpi (orbax params)" in text and "parameters:  616,720 (51 stored tensors" in text
    assert "trained:     no ravel.json" in text
    write_training_record(back, TrainingRecord(10, 48, False, 2, (True, True, False)))
    assert cli.main(["inspect", str(back)]) == 0
    text = capsys.readouterr().out
    assert "horizon:     10, max_token_len 48" in text
    assert "trained:     ravel.json: slots of 2 actions, state in prompt False, relative dims RR." in text


def test_cli_reports_errors_on_stderr(fixture_ckpt, fixture_dir, tmp_path, capsys):
    assert cli.main(["to-pytorch", str(fixture_ckpt), str(tmp_path), "--quiet"]) == 2
    assert f"ravel-convert: error: {tmp_path}: already exists (pass --overwrite" in capsys.readouterr().err
    assert cli.main(["inspect", str(fixture_dir / "pytorch")]) == 2
    assert "cannot tell the attention head sizes" in capsys.readouterr().err
    assert cli.main(["inspect", str(fixture_dir / "pytorch"), "--head-dim", "16", "--vision-heads", "3"]) == 0
    assert "parameters:  616,720 (132 stored tensors" in capsys.readouterr().out
