"""One training step as a pure function of (TrainState, StreamingBatch), and its jitted form.

Gradients are taken with respect to `state.trained` only; the frozen tree enters as a constant,
so the VLM prefill (which reads frozen leaves only) keeps no activations for a backward pass.
Step s draws its noise and profile from fold_in(state.rng, s), so a resumed run repeats an
uninterrupted one exactly. With `augment`, that key splits into (loss key, augmentation key) and
the observation's images get openpi's training augmentations (`ravel_jax.training.augment`)
before the loss, on device, one key per example.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
import optax

from ravel_jax.training.augment import augment_observation
from ravel_jax.training.objective import ObjectiveConfig, StreamingBatch, streaming_loss
from ravel_jax.training.state import ModelBinder, TrainState, merge_params

Array = jax.Array
StepFn = Callable[[TrainState, StreamingBatch], tuple[TrainState, dict[str, Array]]]


def make_train_step(
    binder: ModelBinder,
    objective: ObjectiveConfig,
    optimizer: optax.GradientTransformation,
    schedule: optax.Schedule,
    ema_decay: float | None = None,
    augment: bool = False,
) -> StepFn:
    """`train_step(state, batch) -> (next state, metrics)`, metrics float32 scalars: loss,
    grad_norm (before clipping), param_norm (trained leaves, LoRA factors included), lr (of this
    step), valid_fraction (unmasked target tokens). `augment`: openpi's image augmentations."""
    if ema_decay is not None and not 0.0 < ema_decay < 1.0:
        raise ValueError(f"ema_decay must lie in (0, 1), got {ema_decay}")

    def train_step(state: TrainState, batch: StreamingBatch):
        rng = jax.random.fold_in(jax.random.wrap_key_data(state.rng), state.step)
        if augment:
            rng, augment_rng = jax.random.split(rng)
            batch = dataclasses.replace(batch, obs=augment_observation(augment_rng, batch.obs))

        def loss_fn(trained):
            model = binder.bind(merge_params(trained, state.frozen))
            return streaming_loss(model, batch, rng, objective)

        (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.trained)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.trained)
        trained = optax.apply_updates(state.trained, updates)
        ema = state.ema
        if ema is not None:
            if ema_decay is None:
                raise ValueError("the state keeps an EMA but no ema_decay was given")
            ema = jax.tree.map(lambda e, p: ema_decay * e + (1.0 - ema_decay) * p, ema, trained)
        metrics = {
            "loss": loss,
            "grad_norm": optax.tree.norm(grads),
            "param_norm": optax.tree.norm(trained),
            "lr": jnp.asarray(schedule(state.step), jnp.float32),
            **aux,
        }
        next_state = TrainState(
            step=state.step + 1,
            trained=trained,
            frozen=state.frozen,
            opt_state=opt_state,
            ema=ema,
            rng=state.rng,
        )
        return next_state, metrics

    return train_step


def jit_train_step(train_step: StepFn, state_shardings, batch_shardings, replicated) -> StepFn:
    """The step jitted with explicit placements; the input state is donated."""
    return jax.jit(
        train_step,
        in_shardings=(state_shardings, batch_shardings),
        out_shardings=(state_shardings, replicated),
        donate_argnums=0,
    )
