"""How far two ways of compiling the prefill (`RollingPolicy(prefill_gemms=...)`) are apart on
one observation, at pi0.5 size with random bf16 weights: the largest difference in the KV cache,
and in the first rolling step's actions from the same state.

  python benchmarks/compare_prefill.py --layout serving --attention pallas_layers \\
      --prefill-gemms cublas,cublas_geglu

Prints a Markdown table (and appends it to --results); run on a GPU for the GPU-only options.
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np
from bench_rolling import benchmark_model_config, random_observation, random_params, setup_label, size_label
from flax import nnx
from report import markdown_table, provenance, publish

from ravel_jax.models.serving import ATTENTION_IMPLEMENTATIONS
from ravel_jax.rolling import PREFILL_GEMMS, RollingConfig, RollingPolicy, temporal_offset


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--layout", choices=["serving", "stacked"], default="serving")
    parser.add_argument("--attention", choices=ATTENTION_IMPLEMENTATIONS, default="xla")
    parser.add_argument("--prefill-gemms", required=True,
                        help=f"two of {', '.join(PREFILL_GEMMS)}, comma-separated: the reference, then the variant")
    parser.add_argument("--small", action="store_true", help="fixture-size model (CPU smoke run)")
    parser.add_argument("--results", help="Markdown file to append the table to")
    args = parser.parse_args(argv)
    names = args.prefill_gemms.split(",")
    if len(names) != 2 or not set(names) <= set(PREFILL_GEMMS):
        raise SystemExit(f"--prefill-gemms: give two of {PREFILL_GEMMS}, got {args.prefill_gemms!r}")

    config = benchmark_model_config(horizon=10, text_tokens=200, small=args.small)
    graphdef, params = random_params(config, seed=0)
    obs = random_observation(config, 1)
    delta = temporal_offset(jnp.array([3]), 10)
    results = []
    for name in names:
        policy = RollingPolicy(nnx.merge(graphdef, params), RollingConfig(10, 1), args.layout, args.attention, name)
        context = policy.encode_context(policy.params, obs)
        state = policy.init_state(jax.random.key(2), 1)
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
        f"{provenance()}; batch 1, 3 cameras, 200 text tokens, random weights; {names[1]} against {names[0]}.",
        [markdown_table(["output", "largest value:", "largest difference:", "mean difference:"], rows)],
        args.results,
    )


if __name__ == "__main__":
    main()
