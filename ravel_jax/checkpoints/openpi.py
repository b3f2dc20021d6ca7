"""openpi checkpoint I/O: orbax `params/` trees and the `<ckpt>/assets/<asset_id>/` layout.

A checkpoint directory, as openpi's `policies/policy_config.py` reads it:

    <ckpt>/params/                          orbax PyTree checkpoint (OCDBT, not zarr3) whose tree
                                            is {"params": <parameter tree>}
    <ckpt>/assets/<asset_id>/norm_stats.json
                                            one folder per asset id; an id may contain "/"
                                            (pi05_libero: "physical-intelligence/libero")

Parameter trees here are openpi's "pure dicts": nested dicts keyed by module name, leaves are
arrays, layers stacked along a leading depth axis (openpi-spec section 3). Paths are written
'/'-joined, for example `PaliGemma/llm/layers/attn/q_einsum/w` of shape [L, N, D, H].

Two stored forms exist and both are read:
  * openpi's training writer stores `nnx.State`, so every stored path ends in a `value` level
    (`params/.../q_einsum/w/value`);
  * a pure dict saved with `ocp.PyTreeCheckpointer().save` has no such level.
As openpi's `restore_params` does, the trailing `value` level is removed when every stored path
ends in it. `write_params` writes the pure-dict form: openpi's `restore_params` reads both forms
(the fixture's `restored_pure_dict_*` outputs were made that way; our written checkpoints were
also restored, bit for bit, with openpi's restore logic under its pinned orbax 0.11.13), and it
needs no knowledge of nnx internals.

Leaves are restored one at a time, straight into the requested dtype and sharding through orbax
restore arguments (tensorstore casts while reading), so beyond the arrays already returned a
read holds only the leaf in transit (its decoded chunks and, for `jax.Array`, one host buffer),
never a second copy of the weights. A read error names the parameter and the directory.

Writing streams the same way: `write_params` stores numpy leaves and `LazyLeaf`s (a leaf built
only when it is stored, as the PyTorch importer builds each leaf from its torch tensors) one at
a time, through orbax's own numpy handler, so a tree of lazy leaves is written holding one leaf
and never the weights. The output goes to a temporary sibling and is renamed when complete.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import os
import pathlib
import shutil
import uuid
from collections.abc import Callable, Iterator, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from etils import epath
from tqdm import tqdm

from ravel_jax.checkpoints.training_record import TrainingRecord, write_training_record
from ravel_jax.config import GemmaConfig, Pi0Config, SiglipConfig
from ravel_jax.errors import CheckpointError, CheckpointMismatchError, NormStatsError
from ravel_jax.models.pi0 import param_shapes
from ravel_jax.normalize import NORM_STATS_FILENAME, load_norm_stats, save_norm_stats

PARAMS_KEY = "params"
NNX_VALUE_KEY = "value"

# Config fields that the weights do not determine, with openpi's defaults. action_horizon: 50;
# max_token_len: 200 for pi0.5, 48 for pi0 (Pi0Config chooses it when left as None).
NON_WEIGHT_FIELDS = ("action_horizon", "max_token_len", "dtype", "image_keys")

# Largest zarr chunk `write_params` writes. Reading decodes one chunk at a time into the output,
# so chunking bounds what a read holds beyond the arrays it returns; openpi reads any chunking.
WRITE_CHUNK_BYTES = 64 * 2**20
# Target size of the OCDBT data files `write_params` writes (orbax's default is 2 GiB on local
# disks). Tensorstore buffers a data file's worth of encoded chunks before writing it, so this
# bounds what a write holds beyond the leaf being stored; readers are indifferent to it.
WRITE_DATA_FILE_BYTES = WRITE_CHUNK_BYTES

# Paths whose presence tells the model kind (openpi-spec section 3).
_PI05_MARKERS = ("time_mlp_in/kernel", "PaliGemma/llm/final_norm_1/Dense_0/kernel")
_PI0_MARKERS = ("state_proj/kernel", "action_time_mlp_in/kernel")
_KIND_NAMES = {True: "pi0.5", False: "pi0"}
# Present when the checkpoint carries RAVEL's temporal-offset encoder.
OFFSET_MARKER = "offset_mlp_in/kernel"


# ----------------------------------------------------------------------------------------------
# Trees and paths
# ----------------------------------------------------------------------------------------------


def flatten(tree: Mapping, prefix: str = "") -> dict[str, Any]:
    """Nested mapping -> {'/'-joined path: leaf}, sorted by path. A flat mapping passes through."""
    flat = {}
    for key, value in tree.items():
        if not isinstance(key, str):
            raise TypeError(f"{prefix}{key!r}: parameter tree keys must be strings")
        path = f"{prefix}{key}"
        if isinstance(value, Mapping):
            flat.update(flatten(value, path + "/"))
        else:
            flat[path] = value
    return dict(sorted(flat.items()))


def unflatten(flat: Mapping[str, Any]) -> dict:
    """{'/'-joined path: leaf} -> nested dict."""
    tree: dict = {}
    for path, value in flat.items():
        *parents, name = path.split("/")
        node = tree
        for part in parents:
            node = node.setdefault(part, {})
        node[name] = value
    return tree


def _shapes(tree_or_dir) -> dict[str, tuple[int, ...]]:
    """Path -> shape of a params dir, a nested tree (leaves with `.shape`) or `param_metadata`."""
    if isinstance(tree_or_dir, (str, os.PathLike)):
        return {path: shape for path, (shape, _) in param_metadata(tree_or_dir).items()}
    shapes = {}
    for path, leaf in flatten(tree_or_dir).items():
        if hasattr(leaf, "shape"):
            shapes[path] = tuple(leaf.shape)
        elif isinstance(leaf, tuple) and len(leaf) == 2:
            shapes[path] = tuple(leaf[0])
        else:
            raise TypeError(f"{path}: expected an array, a ShapeDtypeStruct or (shape, dtype)")
    return shapes


# ----------------------------------------------------------------------------------------------
# Reading
# ----------------------------------------------------------------------------------------------


def _params_path(params_dir) -> epath.Path:
    path = pathlib.Path(params_dir)
    if not path.is_dir():
        raise CheckpointError(f"{path}: no such params directory")
    if not (path / "_METADATA").is_file():
        raise CheckpointError(
            f"{path}: not an orbax PyTree checkpoint (no _METADATA file); "
            "expected the `params/` directory of an openpi checkpoint"
        )
    return epath.Path(path.absolute())  # orbax reads OCDBT only from an absolute path


def _stored_leaves(params_dir) -> tuple[epath.Path, dict[str, tuple[tuple[str, ...], Any]]]:
    """Reads the tree metadata: {path without `value`: (stored key tuple, ArrayMetadata)}."""
    path = _params_path(params_dir)
    try:
        metadata = ocp.PyTreeCheckpointHandler().metadata(path)
        tree = metadata.tree
    except Exception as error:  # orbax and tensorstore raise bare Exception and ValueError
        raise CheckpointError(
            f"{path}: cannot read the checkpoint metadata (_METADATA, manifest.ocdbt): "
            f"{_first_line(error)}"
        ) from error
    if not isinstance(tree, Mapping) or PARAMS_KEY not in tree:
        keys = sorted(tree) if isinstance(tree, Mapping) else type(tree).__name__
        raise CheckpointError(f"{path}: stored tree has no top-level {PARAMS_KEY!r} key: {keys}")
    stored = {tuple(p.split("/")): leaf for p, leaf in flatten(tree[PARAMS_KEY]).items()}
    if not stored:
        raise CheckpointError(f"{path}: the stored {PARAMS_KEY!r} tree has no leaves")
    strip = all(len(keys) > 1 and keys[-1] == NNX_VALUE_KEY for keys in stored)
    leaves = {}
    for keys, leaf in stored.items():
        name = "/".join(keys[:-1] if strip else keys)
        leaves[name] = ((PARAMS_KEY, *keys), leaf)
    return path, dict(sorted(leaves.items()))


def param_metadata(params_dir) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """{path: (shape, stored dtype)} of a `params/` directory, sorted by path; reads no data.

    Paths are '/'-joined without the `value` level, whichever form is stored.
    """
    _, leaves = _stored_leaves(params_dir)
    return {
        name: (tuple(leaf.shape), np.dtype(leaf.dtype)) for name, (_, leaf) in leaves.items()
    }


def _default_sharding() -> jax.sharding.Sharding:
    """openpi's default: replicated over a 1-D mesh of every device."""
    mesh = jax.sharding.Mesh(np.asarray(jax.devices()), ("x",))
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())


def _restore_args(restore_type, dtype, sharding, name):
    if restore_type is np.ndarray:
        return ocp.RestoreArgs(restore_type=np.ndarray, dtype=dtype)
    if isinstance(sharding, Mapping):
        sharding = sharding[name]
    return ocp.ArrayRestoreArgs(restore_type=jax.Array, dtype=dtype, sharding=sharding)


def iter_params(
    params_dir,
    dtype=None,
    sharding: jax.sharding.Sharding | Mapping | None = None,
    restore_type: type = jax.Array,
    paths: list[str] | None = None,
) -> Iterator[tuple[str, jax.Array | np.ndarray]]:
    """Yields (path, array) one leaf at a time, in sorted path order; for streaming converters.

    Args:
      params_dir: the orbax `params/` directory.
      dtype: None keeps the stored dtype; otherwise every leaf is cast while it is read
        (`jnp.bfloat16` as openpi serves, `jnp.float32` for training).
      sharding: for `restore_type=jax.Array`: one `jax.sharding.Sharding` for every leaf, or a
        (nested or flat) dict of shardings keyed by path; None replicates over all devices.
      restore_type: `jax.Array` or `np.ndarray` (host arrays; then `sharding` must be None).
      paths: restrict to these paths (default: all, see `param_metadata`).

    Raises CheckpointError naming the parameter and directory when a leaf cannot be read.
    """
    if restore_type not in (jax.Array, np.ndarray):
        raise ValueError(f"restore_type must be jax.Array or np.ndarray, got {restore_type!r}")
    if restore_type is np.ndarray and sharding is not None:
        raise ValueError("sharding applies to restore_type=jax.Array only")
    dtype = None if dtype is None else jnp.dtype(dtype)
    if restore_type is jax.Array and sharding is None:
        sharding = _default_sharding()
    elif isinstance(sharding, Mapping):
        sharding = flatten(sharding)
    path, leaves = _stored_leaves(params_dir)
    if paths is not None:
        unknown = sorted(set(paths) - set(leaves))
        if unknown:
            raise CheckpointMismatchError(f"{path}: no stored parameter {', '.join(unknown)}")
        leaves = {name: leaves[name] for name in sorted(paths)}
    if isinstance(sharding, Mapping):
        unplaced = sorted(set(leaves) - set(sharding))
        if unplaced:
            raise ValueError(f"no sharding given for {', '.join(unplaced)}")
    handler = ocp.PyTreeCheckpointHandler()
    for name, (keys, leaf) in leaves.items():
        args = _restore_args(restore_type, dtype, sharding, name)
        item, restore_args = leaf, args
        for key in reversed(keys):
            item, restore_args = {key: item}, {key: restore_args}
        try:
            restored = handler.restore(
                path,
                args=ocp.args.PyTreeRestore(
                    item=item, restore_args=restore_args, partial_restore=True
                ),
            )
        except Exception as error:  # orbax re-raises tensorstore failures as bare Exception
            raise CheckpointError(
                f"{path}: cannot read parameter {name} (stored as {'.'.join(keys)}): "
                f"{_first_line(error.__cause__ or error)}"
            ) from error
        for key in keys:
            restored = restored[key]
        yield name, restored


def read_params(
    params_dir,
    dtype=None,
    sharding: jax.sharding.Sharding | Mapping | None = None,
    restore_type: type = jax.Array,
    progress: bool = True,
) -> dict:
    """Reads a `params/` directory into a nested pure dict (no `value` level).

    Arguments as `iter_params`. With `restore_type=jax.Array` every leaf is a `jax.Array` in
    `dtype` (None: as stored) placed by `sharding`; each leaf is read straight into that form,
    so the weights are never held twice. `progress` shows a bar over the leaves.
    """
    names = param_metadata(params_dir)
    flat = {}
    leaves = iter_params(params_dir, dtype, sharding, restore_type)
    for name, array in tqdm(leaves, total=len(names), desc="reading params", disable=not progress):
        flat[name] = array
    return unflatten(flat)


def list_assets(ckpt_dir) -> dict[str, pathlib.Path]:
    """{asset_id: path of its norm_stats.json} under `<ckpt_dir>/assets`, sorted by asset id.

    An asset id is the folder path below `assets/` ('/'-joined, e.g. `physical-intelligence/
    libero`). A checkpoint without an `assets/` folder has no assets.
    """
    assets = pathlib.Path(ckpt_dir) / "assets"
    if not assets.is_dir():
        return {}
    found = {
        file.parent.relative_to(assets).as_posix(): file
        for file in assets.rglob(NORM_STATS_FILENAME)
        if file.parent != assets
    }
    return dict(sorted(found.items()))


def read_checkpoint(ckpt_dir, dtype=None, **overrides):
    """Reads `<ckpt_dir>/params` and `<ckpt_dir>/assets/<asset_id>/norm_stats.json`.

    Returns (config, params, norm_stats_by_asset_id): the `Pi0Config` inferred from the weights
    (`overrides` as `infer_config`), the nested pure-dict params as `jax.Array` in `dtype`
    (None: as stored; openpi serves `jnp.bfloat16`), and {asset_id: `load_norm_stats(file)`}.
    The stored tree is checked against the model the config builds (`check_params`, no extra
    leaves allowed) before any weight is read. `ravel_jax.models.pi0.model_from_params(config,
    params)` then gives the model.
    """
    ckpt_dir = pathlib.Path(ckpt_dir)
    params_dir = ckpt_dir / PARAMS_KEY
    if not params_dir.is_dir():
        raise CheckpointError(f"{ckpt_dir}: no {PARAMS_KEY}/ directory (not an openpi checkpoint)")
    metadata = param_metadata(params_dir)
    config = infer_config(metadata, **overrides)
    check_params(metadata, param_shapes(config))
    norm_stats = {asset: load_norm_stats(file) for asset, file in list_assets(ckpt_dir).items()}
    return config, read_params(params_dir, dtype), norm_stats


# ----------------------------------------------------------------------------------------------
# Model kind, sizes and tree checks
# ----------------------------------------------------------------------------------------------


def model_kind(tree_or_dir) -> bool:
    """True for pi0.5 (adaRMS `Dense_0`, `time_mlp_in`), False for pi0 (`state_proj`, ...).

    `tree_or_dir` as `infer_config`. Raises CheckpointError when neither or both are present.
    """
    return _kind(_shapes(tree_or_dir))


def _kind(shapes: Mapping[str, tuple[int, ...]]) -> bool:
    pi05 = [p for p in _PI05_MARKERS if p in shapes]
    pi0 = [p for p in _PI0_MARKERS if p in shapes]
    if pi05 and pi0:
        raise CheckpointError(f"cannot tell pi0 from pi0.5: found both {pi05} and {pi0}")
    if not pi05 and not pi0:
        markers = _PI05_MARKERS + _PI0_MARKERS
        raise CheckpointError(f"cannot tell pi0 from pi0.5: found none of {markers}")
    return bool(pi05)


def _other_kind(found_pi05: bool, wanted_pi05: bool) -> CheckpointError:
    evidence = ", ".join(_PI05_MARKERS if found_pi05 else _PI0_MARKERS)
    return CheckpointError(
        f"the checkpoint holds a {_KIND_NAMES[found_pi05]} model (it has {evidence}), "
        f"but a {_KIND_NAMES[wanted_pi05]} model was asked for"
    )


def _shape(shapes: Mapping[str, tuple[int, ...]], path: str, rank: int) -> tuple[int, ...]:
    if path not in shapes:
        raise CheckpointMismatchError(f"{path}: missing from the parameter tree")
    shape = shapes[path]
    if len(shape) != rank:
        raise CheckpointMismatchError(f"{path}: expected rank {rank}, found shape {shape}")
    return shape


def _gemma(shapes, suffix: str) -> GemmaConfig:
    """One Gemma expert's sizes from its stacked attention and MLP weights (suffix '' or '_1')."""
    layers = "PaliGemma/llm/layers"
    depth, num_heads, width, head_dim = _shape(shapes, f"{layers}/attn/q_einsum{suffix}/w", 4)
    num_kv_heads = _shape(shapes, f"{layers}/attn/kv_einsum{suffix}/w", 5)[2]
    mlp_dim = _shape(shapes, f"{layers}/mlp{suffix}/linear", 3)[1]
    return GemmaConfig(
        width=width,
        depth=depth,
        mlp_dim=mlp_dim,
        num_heads=num_heads,
        num_kv_heads=num_kv_heads,
        head_dim=head_dim,
    )


def _siglip(shapes) -> SiglipConfig:
    img = "PaliGemma/img"
    block = f"{img}/Transformer/encoderblock"
    patch, patch_w, _, width = _shape(shapes, f"{img}/embedding/kernel", 4)
    depth, _, mlp_dim = _shape(shapes, f"{block}/MlpBlock_0/Dense_0/kernel", 3)
    num_heads = _shape(shapes, f"{block}/MultiHeadDotProductAttention_0/query/kernel", 4)[2]
    num_patches = _shape(shapes, f"{img}/pos_embedding", 3)[1]
    side = math.isqrt(num_patches)
    if patch != patch_w or side * side != num_patches:
        raise CheckpointMismatchError(
            f"{img}: patch kernel {shapes[f'{img}/embedding/kernel']} and pos_embedding "
            f"{shapes[f'{img}/pos_embedding']} do not describe a square grid of square patches"
        )
    return SiglipConfig(
        width=width,
        depth=depth,
        mlp_dim=mlp_dim,
        num_heads=num_heads,
        patch_size=patch,
        image_size=side * patch,
    )


def infer_config(tree_or_dir, **overrides) -> Pi0Config:
    """The `Pi0Config` a parameter tree describes, from its paths and shapes alone.

    `tree_or_dir`: a `params/` directory, a nested tree whose leaves have `.shape` (arrays,
    `jax.ShapeDtypeStruct`), or the flat output of `param_metadata`.

    The kind comes from marker paths (pi0.5: `time_mlp_in`, adaRMS `Dense_0`; pi0: `state_proj`,
    `action_time_mlp_in`); widths, depths, MLP sizes, heads, KV heads and head_dim of both Gemma
    experts, the SigLIP sizes, the vocabulary and action_dim come from shapes;
    `offset_conditioning` from the presence of RAVEL's `offset_mlp_in`. The weights do not
    fix `action_horizon`, `max_token_len`, `dtype` or `image_keys`: pass them as overrides, else
    openpi's defaults apply (horizon 50; token length 200 for pi0.5, 48 for pi0; bfloat16).
    An override of a field the weights do fix must agree with them: `pi05` that disagrees raises
    CheckpointError (the other model kind), any other field CheckpointMismatchError.
    """
    shapes = _shapes(tree_or_dir)
    pi05 = _kind(shapes)
    vocab_size = _shape(shapes, "PaliGemma/llm/embedder/input_embedding", 2)[0]
    action_dim = _shape(shapes, "action_in_proj/kernel", 2)[0]
    try:
        inferred = dict(
            pi05=pi05,
            vlm=_gemma(shapes, ""),
            expert=_gemma(shapes, "_1"),
            vision=_siglip(shapes),
            vocab_size=vocab_size,
            action_dim=action_dim,
            offset_conditioning=OFFSET_MARKER in shapes,
        )
        config = Pi0Config(**inferred)
    except ValueError as error:  # the config's own consistency checks
        message = f"inconsistent sizes in the parameter tree: {error}"
        raise CheckpointMismatchError(message) from error
    for field, value in overrides.items():
        if field in NON_WEIGHT_FIELDS:
            continue
        if field not in inferred:
            raise TypeError(f"infer_config: unknown Pi0Config field {field!r}")
        if field == "pi05" and value != pi05:
            raise _other_kind(pi05, value)
        if value != inferred[field]:
            raise CheckpointMismatchError(
                f"{field}: asked for {value}, the checkpoint's weights give {inferred[field]}"
            )
    return config.replace(**{f: overrides[f] for f in NON_WEIGHT_FIELDS if f in overrides})


def check_params(tree, expected, allow_extra: bool = False) -> None:
    """Checks a parameter tree against the model's expected tree, paths and shapes (not dtypes).

    `tree`: nested pure dict of arrays (or anything `infer_config` accepts). `expected`: nested
    dict of `jax.ShapeDtypeStruct` (`jax.eval_shape` of the model, as a pure dict). Paths in
    `tree` but not in `expected` are an error unless `allow_extra`.

    Raises CheckpointError when the two are of different model kinds (pi0 vs pi0.5), else
    CheckpointMismatchError naming every missing / extra path and every differing shape, one per
    line: `PaliGemma/llm/layers/attn/q_einsum/w: expected (18, 8, 2048, 256), found (18, 8, 1024,
    256)`.
    """
    found, wanted = _shapes(tree), _shapes(expected)
    found_pi05, wanted_pi05 = _kind(found), _kind(wanted)
    if found_pi05 != wanted_pi05:
        raise _other_kind(found_pi05, wanted_pi05)
    problems = [f"{path}: missing from the checkpoint" for path in wanted if path not in found]
    if not allow_extra:
        extra = [path for path in found if path not in wanted]
        problems += [f"{path}: not a parameter of the model" for path in extra]
    problems += [
        f"{path}: expected {wanted[path]}, found {found[path]}"
        for path in wanted
        if path in found and found[path] != wanted[path]
    ]
    if problems:
        raise CheckpointMismatchError("\n".join(problems))


# ----------------------------------------------------------------------------------------------
# Writing
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class LazyLeaf:
    """A leaf that `write_params` materializes only when it stores it.

    `load()` returns the numpy array of `shape` and `dtype`; it is called once, in the tree's
    flattening order (keys sorted at every level), after the previous lazy or numpy leaf is
    stored and released.
    Converters use it to build one leaf at a time (`ravel_jax.checkpoints.pytorch`).
    """

    shape: tuple[int, ...]
    dtype: np.dtype
    load: Callable[[], np.ndarray]

    @property
    def nbytes(self) -> int:
        """Bytes of the array `load` returns (what orbax's write scheduling asks of a leaf)."""
        return math.prod(self.shape) * np.dtype(self.dtype).itemsize


Leaf = jax.Array | np.ndarray | LazyLeaf


class _HostLeafHandler(ocp.type_handlers.TypeHandler):
    """orbax TypeHandler that stores host leaves (numpy arrays, `LazyLeaf`s) one after another.

    Each leaf goes through orbax's own `NumpyHandler`, so the stored form (zarr v2 in OCDBT,
    `value_type` "np.ndarray") is the one `ocp.PyTreeCheckpointer().save` gives a numpy tree, but
    a leaf is materialized only once the previous one is stored, and never copied: orbax's
    default numpy handler deep-copies every leaf of the tree before writing any. Beyond the
    arrays the caller holds, a write holds one leaf and tensorstore's buffers for it.
    `on_stored()` is called after each leaf.
    """

    def __init__(self, on_stored: Callable[[], None]):
        self._numpy = ocp.type_handlers.NumpyHandler(deepcopy_host_arrays=False)
        self._on_stored = on_stored

    def typestr(self) -> str:
        return self._numpy.typestr()

    async def metadata(self, infos):
        return await self._numpy.metadata(infos)

    async def deserialize(self, infos, args=None):
        return await self._numpy.deserialize(infos, args)

    async def serialize(self, values, infos, args=None):
        args = args or [ocp.SaveArgs()] * len(values)
        stores = self._store_in_turn(list(values), list(infos), list(args))
        return [ocp.future.CommitFutureAwaitingContractedSignals(stores, name="host_leaves")]

    async def _store_in_turn(self, values: list, infos: list, args: list) -> None:
        for value, info, arg in zip(values, infos, args):
            array = _materialize(_leaf_path(info), value) if isinstance(value, LazyLeaf) else value
            for commit in await self._numpy.serialize([array], [info], [arg]):
                await asyncio.to_thread(commit.result)
            del array  # released before the next leaf is loaded
            self._on_stored()


def _leaf_path(info: ocp.type_handlers.ParamInfo) -> str:
    """The '/'-joined parameter path of a leaf of {"params": tree}, as `flatten` writes it."""
    return "/".join(str(getattr(key, "key", key)) for key in info.keypath[1:])


def _materialize(name: str, leaf: LazyLeaf) -> np.ndarray:
    array = leaf.load()
    if not isinstance(array, np.ndarray):
        raise TypeError(f"{name}: LazyLeaf.load returned {type(array).__name__}, not a numpy array")
    if tuple(array.shape) != tuple(leaf.shape) or array.dtype != np.dtype(leaf.dtype):
        raise CheckpointMismatchError(
            f"{name}: LazyLeaf declared {tuple(leaf.shape)} {np.dtype(leaf.dtype)}, "
            f"load returned {tuple(array.shape)} {array.dtype}"
        )
    return array


def _checked_leaves(tree: Mapping) -> dict[str, Leaf]:
    if not isinstance(tree, Mapping):
        raise TypeError(f"params must be a nested dict of arrays, got {type(tree).__name__}")
    flat = flatten(tree)
    if not flat:
        raise ValueError("params: the tree has no leaves")
    for path, leaf in flat.items():
        if not isinstance(leaf, (jax.Array, np.ndarray, LazyLeaf)):
            kind = type(leaf).__name__
            raise TypeError(f"{path}: expected a jax.Array, numpy array or LazyLeaf, got {kind}")
    return flat


def _staged_write(dest, overwrite: bool, fill) -> pathlib.Path:
    """Runs `fill(staging_dir)` in a hidden sibling of `dest`, then renames it to `dest`.

    A failure removes the staging directory and leaves `dest` as it was. With `overwrite`, an
    existing `dest` is moved aside only once the new one is complete, and removed afterwards.
    """
    dest = pathlib.Path(dest).absolute()
    if dest.exists() and not overwrite:
        raise CheckpointError(f"{dest}: already exists (pass overwrite=True to replace it)")
    if not dest.parent.is_dir():
        raise CheckpointError(f"{dest.parent}: parent directory does not exist")
    tag = uuid.uuid4().hex[:8]
    workdir = dest.parent / f".{dest.name}.partial-{tag}"
    workdir.mkdir()
    try:
        staged = workdir / dest.name
        fill(staged)
        if dest.exists():
            old = dest.parent / f".{dest.name}.old-{tag}"
            dest.rename(old)
            staged.rename(dest)
            shutil.rmtree(old)
        else:
            staged.rename(dest)
    finally:
        shutil.rmtree(workdir, ignore_errors=True)
    return dest


def _save_params(params_dir: pathlib.Path, flat: Mapping[str, Leaf], progress: bool) -> None:
    """Stores `flat` as an orbax PyTree checkpoint {"params": tree} in `params_dir` (created).

    Host leaves (numpy, `LazyLeaf`) are stored one at a time by `_HostLeafHandler`, with a bar
    over them when `progress`; `jax.Array` leaves go through orbax's own array handler, which
    stores them as openpi's training writer does.
    """
    host = sum(not isinstance(leaf, jax.Array) for leaf in flat.values())
    with tqdm(total=host, desc="writing params", unit="leaf", disable=not progress or not host) as bar:
        streaming = _HostLeafHandler(on_stored=bar.update)
        registry = ocp.type_handlers.create_type_handler_registry(
            (jax.Array, ocp.type_handlers.get_type_handler(jax.Array)),
            (np.ndarray, streaming),
            (LazyLeaf, streaming),
        )
        handler = ocp.PyTreeCheckpointHandler(
            use_ocdbt=True, use_zarr3=False, type_handler_registry=registry
        )
        tree = {PARAMS_KEY: unflatten(flat)}
        chunking = {path: ocp.SaveArgs(chunk_byte_size=WRITE_CHUNK_BYTES) for path in flat}
        save_args = {PARAMS_KEY: unflatten(chunking)}
        save = ocp.args.PyTreeSave(
            tree, save_args=save_args, ocdbt_target_data_file_size=WRITE_DATA_FILE_BYTES
        )
        ocp.Checkpointer(handler).save(epath.Path(params_dir), args=save)


def write_params(
    params_dir, tree: Mapping, overwrite: bool = False, progress: bool = False
) -> pathlib.Path:
    """Writes a nested pure dict of arrays as an openpi `params/` directory; returns its path.

    The result is an orbax PyTree checkpoint (OCDBT, zarr v2) holding {"params": tree}, without a
    `value` level: the form `ocp.PyTreeCheckpointer().save` gives, which openpi's
    `restore_params` reads. Leaves are `jax.Array`, numpy arrays or `LazyLeaf`s, written in
    their own dtype (bfloat16 included; cast before if needed) in zarr chunks of at most
    `WRITE_CHUNK_BYTES` (openpi's writer uses one chunk per array; both read the same).

    Memory: numpy and lazy leaves are stored one at a time, in the tree's order, without a
    copy, so a tree of `LazyLeaf`s is written holding one leaf (plus tensorstore's buffers for
    it) and never the tree; `jax.Array` leaves are written by orbax's array handler, which
    stages host copies of them. `progress` shows a bar over the numpy and lazy leaves.

    The checkpoint is built in a temporary sibling directory and renamed into place when
    complete; a failure (a `LazyLeaf.load` that raises included) leaves an existing
    `params_dir` as it was. An existing `params_dir` is an error unless `overwrite`.
    """
    flat = _checked_leaves(tree)
    return _staged_write(params_dir, overwrite, lambda staged: _save_params(staged, flat, progress))


def write_checkpoint(
    ckpt_dir,
    params: Mapping,
    assets: Mapping[str, Any],
    overwrite: bool = False,
    progress: bool = False,
    training_record: TrainingRecord | None = None,
) -> pathlib.Path:
    """Writes `<ckpt_dir>/params`, `<ckpt_dir>/assets/<asset_id>/norm_stats.json` and, given a
    `training_record`, `<ckpt_dir>/ravel.json` (`ravel_jax.checkpoints.training_record`).

    `assets`: {asset_id: norm stats}, each value the path of an existing norm_stats.json (copied
    byte for byte) or a {key: NormStats} mapping such as `read_checkpoint` returns (written by
    `ravel_jax.normalize.save_norm_stats`). `params` and `progress` as in `write_params`, whose
    memory bounds hold here too. The whole checkpoint appears at once, or not at all.
    """
    flat = _checked_leaves(params)
    for asset_id in assets:
        parts = pathlib.PurePosixPath(asset_id).parts
        if not parts or asset_id.startswith("/") or any(p in ("..", ".") for p in parts):
            raise ValueError(f"asset id {asset_id!r}: must be a relative path like 'droid'")
        source = assets[asset_id]
        if isinstance(source, (str, os.PathLike)) and not pathlib.Path(source).is_file():
            raise NormStatsError(f"{source}: no such norm stats file (asset {asset_id!r})")

    def fill(staged: pathlib.Path) -> None:
        staged.mkdir()
        _save_params(staged / PARAMS_KEY, flat, progress)
        for asset_id, stats in assets.items():
            target = staged / "assets" / asset_id / NORM_STATS_FILENAME
            target.parent.mkdir(parents=True)
            if isinstance(stats, (str, os.PathLike)):
                shutil.copyfile(stats, target)
            else:
                save_norm_stats(target, stats)
        if training_record is not None:
            write_training_record(staged, training_record)

    return _staged_write(ckpt_dir, overwrite, fill)


def _first_line(error: BaseException) -> str:
    text = str(error).strip()
    return text.splitlines()[0] if text else type(error).__name__
