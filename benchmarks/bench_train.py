"""Streaming-aligned training throughput at full pi0.5 size: samples/s and peak memory, P = 1
against P = 4 offsets per example, up to the largest batch that fits.

Random weights at openpi's sizes (PaliGemma gemma_2b + gemma_300m expert + SigLIP So400m/14),
3 cameras, 200 text tokens, K = 10 slots of h = 1 (LIBERO's H = 10), 32-dim actions, bf16
compute; the VLM frozen (bf16, no optimizer state), the expert and heads trained (f32 master
weights, AdamW). One device. For each P and batch size (ascending; a batch stops the sweep for
its P when XLA says it needs more memory than the device has): the compiled step's memory
(XLA memory analysis: arguments + temporaries), the device's peak bytes in use so far, the median
step time over `--steps` steps after 2 warm-up steps, samples/s and offset-samples/s (B * P /
s). Prints a table and, with --results, appends it with card, date and commit (benchmarks/report.py)
to a Markdown file.

    XLA_PYTHON_CLIENT_MEM_FRACTION=0.95 python3 benchmarks/bench_train.py --results benchmarks/RESULTS.md

An execution that runs out of device memory (RESOURCE_EXHAUSTED) also ends its P's sweep.
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
from report import markdown_table, provenance, publish

from ravel_jax.config import Pi0Config, fixture_config
from ravel_jax.models.pi0 import param_shapes
from ravel_jax.observation import Observation
from ravel_jax.training.objective import ObjectiveConfig, StreamingBatch
from ravel_jax.training.optimizer import OptimizerConfig, lr_schedule, make_optimizer
from ravel_jax.training.state import ModelBinder, init_train_state
from ravel_jax.training.step import make_train_step

GIB = 2**30


def random_state(config: Pi0Config, optimizer, seed: int):
    """A step-0 TrainState with N(0, 0.02) weights, made on the device in one jit."""
    shapes = param_shapes(config)

    @jax.jit
    def make():
        leaves, treedef = jax.tree.flatten(shapes)
        keys = jax.random.split(jax.random.key(seed), len(leaves))
        params = jax.tree.unflatten(
            treedef,
            [0.02 * jax.random.normal(k, leaf.shape, jnp.float32) for k, leaf in zip(keys, leaves)],
        )
        return init_train_state(params, optimizer, frozen_dtype=jnp.bfloat16)

    return make()


def random_batch(config: Pi0Config, batch: int, offsets: int, seed: int) -> StreamingBatch:
    rng = np.random.default_rng(seed)
    size = config.vision.image_size
    obs = Observation(
        images={
            key: jnp.asarray(rng.uniform(-1, 1, (batch, size, size, 3)), jnp.float32)
            for key in config.image_keys
        },
        image_masks={key: jnp.ones((batch,), jnp.bool_) for key in config.image_keys},
        state=jnp.asarray(rng.normal(size=(batch, config.action_dim)), jnp.float32),
        tokenized_prompt=jnp.asarray(
            rng.integers(0, 1000, (batch, config.max_token_len)), jnp.int32
        ),
        tokenized_prompt_mask=jnp.ones((batch, config.max_token_len), jnp.bool_),
    )
    horizon = config.action_horizon
    return StreamingBatch(
        obs=obs,
        actions=jnp.asarray(
            rng.normal(size=(batch, offsets, horizon, config.action_dim)), jnp.float32
        ),
        action_mask=jnp.ones((batch, offsets, horizon), jnp.bool_),
        offsets=jnp.asarray(rng.integers(0, 10, (batch, offsets)), jnp.int32),
    )


def device_limit_bytes() -> int | None:
    stats = jax.devices()[0].memory_stats() or {}
    return stats.get("bytes_limit")


def peak_bytes() -> float:
    stats = jax.devices()[0].memory_stats() or {}
    return float(stats.get("peak_bytes_in_use", float("nan")))


def out_of_memory(error: Exception) -> bool:
    return "RESOURCE_EXHAUSTED" in str(error) or "Out of memory" in str(error)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", default="32,64,128,192,256", help="batch sizes, ascending")
    parser.add_argument("--offsets", default="1,4", help="offsets per example P")
    parser.add_argument("--steps", type=int, default=10, help="timed steps per configuration")
    parser.add_argument("--results", help="Markdown file to append the table to")
    parser.add_argument(
        "--tiny", action="store_true", help="the fixture-size model (a CPU smoke run)"
    )
    args = parser.parse_args(argv)
    batches = [int(b) for b in args.batches.split(",")]
    offset_counts = [int(p) for p in args.offsets.split(",")]

    config = Pi0Config(pi05=True, action_horizon=10, max_token_len=200, offset_conditioning=True)
    model_label = "pi0.5 size"
    if args.tiny:
        config, model_label = fixture_config(offset_conditioning=True), "fixture size (smoke run)"
    objective = ObjectiveConfig(num_slots=10, actions_per_slot=1)
    opt_config = OptimizerConfig(peak_lr=5e-5, warmup_steps=100, decay_steps=5000)
    optimizer = make_optimizer(opt_config)
    step = jax.jit(
        make_train_step(ModelBinder(config), objective, optimizer, lr_schedule(opt_config)),
        donate_argnums=0,
    )
    state = random_state(config, optimizer, 0)
    trained = sum(x.size for x in jax.tree.leaves(state.trained))
    frozen = sum(x.size for x in jax.tree.leaves(state.frozen))
    limit = device_limit_bytes()
    print(f"trained {trained / 1e6:.1f} M params (f32), frozen {frozen / 1e6:.1f} M (bf16)")
    print(f"device memory limit: {limit} bytes")

    rows = []
    for p in offset_counts:
        for b in batches:
            batch = random_batch(config, b, p, seed=b * 10 + p)
            try:
                compiled = step.lower(state, batch).compile()
                memory = compiled.memory_analysis()
                need = (
                    memory.argument_size_in_bytes
                    + memory.temp_size_in_bytes
                    + memory.output_size_in_bytes
                    - memory.alias_size_in_bytes
                )
                if limit is not None and need > limit:
                    print(f"P={p} B={b}: needs {need / GIB:.1f} GiB > {limit / GIB:.1f} GiB; stop")
                    break
                times = []
                for i in range(2 + args.steps):
                    start = time.perf_counter()
                    state, metrics = compiled(state, batch)
                    jax.block_until_ready(metrics["loss"])
                    if i >= 2:
                        times.append(time.perf_counter() - start)
            except jax.errors.JaxRuntimeError as error:
                if not out_of_memory(error):
                    raise
                print(f"P={p} B={b}: out of device memory, stopping P={p}")
                del batch
                if any(leaf.is_deleted() for leaf in jax.tree.leaves(state)):
                    state = random_state(config, optimizer, 0)
                break
            median = statistics.median(times)
            peak = peak_bytes() / GIB
            rows.append((p, b, median * 1e3, b / median, b * p / median, need / GIB, peak))
            loss = float(metrics["loss"])
            print(f"P={p} B={b}: {median * 1e3:.1f} ms/step, {b / median:.1f} samples/s, loss {loss:.3f}")

    by_key = {(r[0], r[1]): r[2] for r in rows}
    table_rows = []
    for p, b, ms, sps, osps, need, peak in rows:
        ratio = f"{ms / by_key[(1, b)]:.2f}" if p != 1 and (1, b) in by_key else ""
        table_rows.append([p, b, f"{ms:.1f}", f"{sps:.1f}", f"{osps:.1f}", f"{need:.1f}", f"{peak:.1f}", ratio])
    publish(
        f"Streaming-aligned training throughput, {model_label}, VLM frozen",
        f"{provenance()}; 3 cameras, 200 text tokens, K=10, h=1; trained {trained / 1e6:.1f} M f32, "
        f"frozen {frozen / 1e6:.1f} M bf16; median of {args.steps} steps. step memory: XLA memory "
        "analysis (args + temps + outputs - aliased); peak: device peak bytes in use so far in this "
        "process. P4/P1: step time of P = 4 over P = 1 at the same batch.",
        markdown_table(
            ["P:", "batch:", "ms/step:", "samples/s:", "offset-samples/s:", "step memory GiB:", "peak GiB:", "P4/P1:"],
            table_rows,
        ),
        args.results,
    )

if __name__ == "__main__":
    main()
