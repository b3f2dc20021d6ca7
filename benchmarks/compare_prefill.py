"""How far two ways of compiling the prefill (`RollingPolicy(prefill_gemms=...)`) are apart on
a batch of observations, at pi0.5 size with random weights (bf16, or float32 with
--param-dtype): the largest difference in the KV cache, and in the first rolling step's actions
from the same state. Observation 0 is whole; in the others of a --batch the second half of the
prompt is padding, and in every other one the last camera is missing (its image mask off).

  python benchmarks/compare_prefill.py --layout serving --attention pallas_layers \\
      --prefill-gemms cublas,cublas_geglu [--batch 2] [--param-dtype float32]

Prints a Markdown table (and appends it to --results); run on a GPU for the GPU-only options.
"""

from __future__ import annotations

import argparse
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from bench_rolling import benchmark_model_config, random_observation, random_params, setup_label, size_label
from flax import nnx
from report import markdown_table, provenance, publish

from ravel_jax.models.serving import ATTENTION_IMPLEMENTATIONS
from ravel_jax.rolling import PREFILL_GEMMS, RollingConfig, RollingPolicy, temporal_offset


def padded_batch(config, batch: int):
    """`batch` random observations as one: observation 0 whole, in the others the second half of
    the prompt padding, and in the odd ones the last camera missing."""
    items = [random_observation(config, seed) for seed in range(batch)]
    last = config.image_keys[-1]
    for i, obs in enumerate(items[1:], start=1):
        prompt_mask = obs.tokenized_prompt_mask.at[:, config.max_token_len // 2 :].set(False)
        image_masks = {**obs.image_masks, last: obs.image_masks[last] & (i % 2 == 0)}
        items[i] = dataclasses.replace(obs, tokenized_prompt_mask=prompt_mask, image_masks=image_masks)
    return jax.tree.map(lambda *leaves: jnp.concatenate(leaves, axis=0), *items)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--layout", choices=["serving", "stacked"], default="serving")
    parser.add_argument("--attention", choices=ATTENTION_IMPLEMENTATIONS, default="xla")
    parser.add_argument("--prefill-gemms", required=True,
                        help=f"two of {', '.join(PREFILL_GEMMS)}, comma-separated: the reference, then the variant")
    parser.add_argument("--batch", type=int, default=1, help="observations in the batch")
    parser.add_argument("--param-dtype", choices=["bfloat16", "float32"], default="bfloat16",
                        help="the weights' dtype (the activations are bf16 either way)")
    parser.add_argument("--small", action="store_true", help="fixture-size model (CPU smoke run)")
    parser.add_argument("--results", help="Markdown file to append the table to")
    args = parser.parse_args(argv)
    names = args.prefill_gemms.split(",")
    if len(names) != 2 or not set(names) <= set(PREFILL_GEMMS):
        raise SystemExit(f"--prefill-gemms: give two of {PREFILL_GEMMS}, got {args.prefill_gemms!r}")

    config = benchmark_model_config(horizon=10, text_tokens=200, small=args.small)
    graphdef, params = random_params(config, seed=0)
    if args.param_dtype == "float32":
        params = jax.tree.map(lambda a: a.astype(jnp.float32) if jnp.issubdtype(a.dtype, jnp.floating) else a, params)
    obs = padded_batch(config, args.batch)
    delta = temporal_offset(jnp.full((args.batch,), 3), 10)
    results = []
    for name in names:
        policy = RollingPolicy(nnx.merge(graphdef, params), RollingConfig(10, 1), args.layout, args.attention, name)
        context = policy.encode_context(policy.params, obs)
        state = policy.init_state(jax.random.key(2), args.batch)
        actions, _ = policy.rolling_step(policy.step_params(policy.params), state, context, delta, obs.state)
        results.append(
            (np.asarray(context.kv_cache.kv.astype(jnp.float32)), np.asarray(actions.astype(jnp.float32)))
        )
        del policy, context
    rows = []
    for what, ref, other in zip(("KV cache", "first step's actions"), *results):
        diff = np.abs(other - ref)
        rows.append([what, f"{np.abs(ref).max():.4g}", f"{diff.max():.4g}", f"{diff.mean():.3g}"])
        print(f"{what}: largest |value| {np.abs(ref).max():.4g}, largest difference {diff.max():.4g}")
    publish(
        f"Prefill variants compared, {size_label(args.small)} {setup_label(args.layout, args.attention, '')}",
        f"{provenance()}; batch {args.batch}, 3 cameras, 200 text tokens, random {args.param_dtype} weights; "
        f"{names[1]} against {names[0]}.",
        [markdown_table(["output", "largest value:", "largest difference:", "mean difference:"], rows)],
        args.results,
    )


if __name__ == "__main__":
    main()
