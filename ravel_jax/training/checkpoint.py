"""Train-state checkpoints (Orbax CheckpointManager) and the export of inference checkpoints.

`<dir>/<step>/state` holds the whole `TrainState` (trained and frozen params, optimizer state,
EMA, step, rng) and `<dir>/<step>/meta` a JSON record (step, data position, anything the program
adds). Saves run asynchronously; the manager keeps the newest `keep` steps and saves every
`save_every` steps. A save still in flight when the process dies never becomes a step
directory, so `latest_step` always names a complete checkpoint and resuming from it repeats the
uninterrupted run exactly (batches and noise are functions of the step).

`export_inference` writes the model in openpi's layout (`params/` +
`assets/<asset_id>/norm_stats.json`), with RAVEL's additions (`offset_mlp_*`, `fop/`) as extra
leaves of the same tree.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import orbax.checkpoint as ocp
from flax import nnx
from jax.experimental import multihost_utils

from ravel_jax.checkpoints.openpi import (
    flatten,
    param_metadata,
    read_params,
    unflatten,
    write_checkpoint,
)
from ravel_jax.checkpoints.training_record import TrainingRecord
from ravel_jax.config import Pi0Config
from ravel_jax.errors import CheckpointError, CheckpointMismatchError
from ravel_jax.models.pi0 import model_params, param_shapes
from ravel_jax.normalize import NormStats
from ravel_jax.training.lora import LoraConfig, fold_lora
from ravel_jax.training.state import TrainState

# Leaves RAVEL adds to an openpi model; a base checkpoint may lack them (they start fresh).
RAVEL_ADDITIONS = ("offset_mlp_in/", "offset_mlp_out/", "fop/")

_FIELDS = ("step", "trained", "frozen", "opt_state", "ema", "rng")


def _as_tree(state: TrainState) -> dict:
    tree = {name: getattr(state, name) for name in _FIELDS}
    if tree["ema"] is None:
        del tree["ema"]
    return tree


def _from_tree(tree: Mapping) -> TrainState:
    return TrainState(**{name: tree.get(name) for name in _FIELDS})


class TrainCheckpointer:
    """Periodic asynchronous train-state saves with keep-last-N and exact resume."""

    def __init__(
        self,
        directory: str | os.PathLike,
        *,
        save_every: int,
        keep: int = 2,
        async_save: bool = True,
    ):
        if save_every < 1 or keep < 1:
            raise ValueError(f"save_every and keep must be >= 1, got {save_every}, {keep}")
        self.directory = os.path.abspath(directory)
        options = ocp.CheckpointManagerOptions(
            max_to_keep=keep,
            save_interval_steps=save_every,
            enable_async_checkpointing=async_save,
            create=True,
        )
        self._manager = ocp.CheckpointManager(
            self.directory, options=options, item_names=("state", "meta")
        )

    def save(
        self, step: int, state: TrainState, meta: Mapping[str, Any], *, force: bool = False
    ) -> bool:
        """Starts saving `state` as `step` if the interval says so (or `force`); returns whether
        a save was started. Returns before the write completes."""
        args = ocp.args.Composite(
            state=ocp.args.StandardSave(_as_tree(state)), meta=ocp.args.JsonSave(dict(meta))
        )
        return self._manager.save(step, args=args, force=force)

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def restore(self, abstract_state: TrainState, shardings: TrainState, step: int | None = None):
        """(state, meta) of `step` (default: the latest), each array placed by `shardings`."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"{self.directory}: no train-state checkpoint to resume from")
        target = jax.tree.map(
            lambda leaf, sharding: jax.ShapeDtypeStruct(leaf.shape, leaf.dtype, sharding=sharding),
            _as_tree(abstract_state),
            _as_tree(shardings),
        )
        restored = self._manager.restore(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardRestore(target), meta=ocp.args.JsonRestore()
            ),
        )
        return _from_tree(restored["state"]), dict(restored["meta"])

    def wait(self) -> None:
        """Blocks until every started save is on disk."""
        self._manager.wait_until_finished()

    def close(self) -> None:
        self._manager.wait_until_finished()
        self._manager.close()


def initial_params(
    config: Pi0Config, base_checkpoint: str | os.PathLike | None = None, seed: int = 0
) -> dict:
    """The starting parameters (float32, openpi layout): the model's fresh init from `seed`, or
    every leaf of `base_checkpoint` (an openpi checkpoint directory holding `params/`).

    The base may lack only RAVEL's additions (offset MLP, FOP), which get their fresh init (the
    offset MLP's last layer is zero, so the extended model starts as the base one). Raises
    CheckpointMismatchError naming any other missing path, an extra path or a shape mismatch.
    """
    if base_checkpoint is None:
        return model_params(config.create(nnx.Rngs(seed)))
    params_dir = os.path.join(base_checkpoint, "params")
    stored = param_metadata(params_dir)
    wanted = flatten(param_shapes(config))
    problems = [
        f"{path}: missing from the base checkpoint"
        for path in wanted
        if path not in stored and not path.startswith(RAVEL_ADDITIONS)
    ]
    problems += [f"{path}: not a parameter of the model" for path in stored if path not in wanted]
    problems += [
        f"{path}: expected {wanted[path].shape}, found {stored[path][0]}"
        for path in wanted
        if path in stored and tuple(stored[path][0]) != tuple(wanted[path].shape)
    ]
    if problems:
        raise CheckpointMismatchError(f"{base_checkpoint}:\n" + "\n".join(problems))
    missing = sorted(set(wanted) - set(stored))

    def fresh_leaves():
        # Under jit only the missing leaves' initialisers survive dead-code elimination.
        fresh = flatten(model_params(config.create(nnx.Rngs(seed))))
        return {path: fresh[path] for path in missing}

    fresh = jax.jit(fresh_leaves)() if missing else {}
    stored_params = flatten(read_params(params_dir, jnp.float32, progress=False))
    return unflatten({**fresh, **stored_params})


def export_inference(
    ckpt_dir: str | os.PathLike,
    state: TrainState,
    norm_stats: Mapping[str, NormStats],
    asset_id: str,
    *,
    use_ema: bool = True,
    overwrite: bool = False,
    lora: LoraConfig | None = None,
    training_record: TrainingRecord | None = None,
):
    """Writes `state`'s model (EMA weights where kept and `use_ema`) as an openpi checkpoint,
    with `training_record` as its `ravel.json` (what serving needs to know of the training run).

    A state trained with LoRA needs its `lora` config: the factors are folded into the weights,
    so the checkpoint holds plain weights (`fold_lora`). Every process must call it (the sharded
    weights are gathered); process 0 writes and gets the path, the others None.
    """
    params = fold_lora(state.params(use_ema=use_ema), lora)
    if jax.process_count() > 1:
        params = multihost_utils.process_allgather(params, tiled=True)
    params = jax.device_get(params)
    if jax.process_index() != 0:
        return None
    return write_checkpoint(
        ckpt_dir, params, {asset_id: dict(norm_stats)}, overwrite=overwrite,
        training_record=training_record,
    )
