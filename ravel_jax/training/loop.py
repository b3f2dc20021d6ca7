"""The training loop: place the state on the mesh, resume or start, step with prefetched
batches, log metrics as JSONL, checkpoint periodically, export the model at the end."""

from __future__ import annotations

import json
import os
import pathlib
import time
from collections.abc import Callable, Mapping

import jax
import jax.numpy as jnp
from tqdm import tqdm

from ravel_jax.checkpoints.training_record import TrainingRecord
from ravel_jax.normalize import NormStats
from ravel_jax.training import sharding
from ravel_jax.training.checkpoint import TrainCheckpointer, export_inference
from ravel_jax.training.config import TrainConfig
from ravel_jax.training.data import Prefetcher, StreamingSampler
from ravel_jax.training.optimizer import lr_schedule, make_optimizer
from ravel_jax.training.state import ModelBinder, TrainState, init_train_state
from ravel_jax.training.step import jit_train_step, make_train_step

METRICS_FILE = "metrics.jsonl"


def run(
    config: TrainConfig,
    sampler: StreamingSampler,
    params: Mapping,
    out_dir: str | os.PathLike,
    *,
    norm_stats: Mapping[str, NormStats],
    asset_id: str,
    on_step: Callable[[int, dict], None] | None = None,
    progress: bool = True,
) -> TrainState:
    """Trains `config.num_steps` steps into `out_dir` and returns the final state.

    `params`: the initial openpi-layout tree (`ravel_jax.training.init.initial_params`).
    `out_dir` gets `checkpoints/` (resumed from when it holds one), `metrics.jsonl` (one line
    per `log_every` steps: step, loss, grad_norm, param_norm, lr, valid_fraction,
    samples_per_s) and at the end `export/` (an openpi checkpoint with `asset_id`; LoRA adapters
    folded into plain weights; `ravel.json` records the horizon, prompt format, slot size
    and relative dims, `ravel_jax.checkpoints.training_record`).
    `on_step(step, metrics)` runs after each step (step counts completed steps).
    """
    out_dir = pathlib.Path(out_dir)
    mesh = sharding.make_mesh(config.fsdp_devices)
    local_batch = sharding.local_batch_size(config.batch_size, mesh)
    optimizer = make_optimizer(config.optimizer)
    frozen_dtype = jnp.dtype(config.frozen_dtype)

    def init(tree):
        return init_train_state(
            tree,
            optimizer,
            stage=config.stage,
            ema=config.ema_decay is not None,
            seed=config.seed,
            frozen_dtype=frozen_dtype,
            lora=config.lora,
        )

    abstract = jax.eval_shape(init, params)
    shardings = sharding.state_shardings(abstract, mesh)
    checkpointer = TrainCheckpointer(
        out_dir / "checkpoints", save_every=config.save_every, keep=config.keep
    )
    if checkpointer.latest_step() is not None:
        state, meta = checkpointer.restore(abstract, shardings)
        start = int(meta["data_position"])
    else:
        state = jax.jit(init, out_shardings=shardings)(params)
        start = 0
    train_step = make_train_step(
        ModelBinder(config.model, config.lora),
        config.objective,
        optimizer,
        lr_schedule(config.optimizer),
        config.ema_decay,
        augment=config.augment,
    )
    example = sampler.batch(0, local_batch)
    step = jit_train_step(
        train_step, shardings, sharding.batch_shardings(example, mesh), sharding.replicated(mesh)
    )
    writer = jax.process_index() == 0
    metrics_path = out_dir / METRICS_FILE
    prefetcher = Prefetcher(lambda index: sampler.batch(index, local_batch), start, config.prefetch)
    bar = tqdm(
        total=config.num_steps,
        initial=start,
        desc=config.name,
        disable=not (progress and writer),
    )
    try:
        last_time, last_step = time.perf_counter(), start
        for index, host_batch in prefetcher:
            if index >= config.num_steps:
                break
            state, metrics = step(state, sharding.put_batch(host_batch, mesh))
            done = index + 1
            log = done % config.log_every == 0 or done == config.num_steps
            if log or on_step is not None:
                values = {key: float(value) for key, value in jax.device_get(metrics).items()}
            if log:
                now = time.perf_counter()
                values["samples_per_s"] = config.batch_size * (done - last_step) / (now - last_time)
                last_time, last_step = now, done
                if writer:
                    with open(metrics_path, "a") as file:
                        file.write(json.dumps({"step": done, **values}) + "\n")
                    bar.set_postfix(loss=f"{values['loss']:.4f}")
            if on_step is not None:
                on_step(done, values)
            meta = {"step": done, "data_position": done, "name": config.name}
            checkpointer.save(done, state, meta, force=done == config.num_steps)
            bar.update(1)
    finally:
        bar.close()
        prefetcher.close()
        checkpointer.close()
    record = TrainingRecord(
        action_horizon=config.model.action_horizon,
        max_token_len=config.model.max_token_len,
        discrete_state_input=sampler.transforms.discrete_state_input,
        actions_per_slot=config.objective.actions_per_slot,
        relative_dims=config.relative_dims,
    )
    export_inference(
        out_dir / "export", state, norm_stats, asset_id, overwrite=True, lora=config.lora,
        training_record=record,
    )
    return state
