"""The action expert's cached attention alone: XLA's einsums against the Pallas decode kernels.

At pi0.5 size (bf16, 10 query tokens of 8 heads, 1 KV head of 256, 968 cached keys, 18 layers,
batch 1), each variant runs the 18 layers' attentions chained in one jit (layer l's output is
layer l + 1's query, as in a rolling step, so they run one after another), reading layer l of
one cache stack:

  xla         the rolling step's attention of today's default: the layer's cache joined to the
              new keys and values, then `ravel_jax.models.gemma.einsum_attention`
  pallas_K    `ravel_jax.models.decode_attention.decode_attention` with K cached keys per
              program (the split over keys that sets the grid: ceil(968 / K) + 1 blocks)

Checked first: each variant's output of one layer against the xla variant's (bf16; the kernels
round the unnormalised probabilities, openpi the normalised ones). Timed: the host clock around
each call with `block_until_ready`, after warm-up; the table gives the median and P95 of the
layers, the median per layer and the ratio to xla, measured in the same run.

  python benchmarks/bench_decode_attention.py --repeats 500 --results benchmarks/RESULTS.md
"""

from __future__ import annotations

import argparse
import functools
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
from report import markdown_table, provenance, publish

from ravel_jax.models.decode_attention import decode_attention
from ravel_jax.models.gemma import LayerCache, einsum_attention

LAYERS, TOKENS, HEADS, HEAD_DIM, CACHED = 18, 10, 8, 256, 968
TOLERANCE = 3e-2  # bf16 outputs of order 1; a wrong key block or mask moves them by ~0.3


def inputs(layers: int, seed: int = 0):
    """(q, cache stack, k_new, v_new, mask) at pi0.5 size; a fifth of the prefix masked out."""
    keys = jax.random.split(jax.random.key(seed), 5)
    q = jax.random.normal(keys[0], (1, TOKENS, HEADS, HEAD_DIM), jnp.bfloat16)
    cache = jax.random.normal(keys[1], (layers, 1, 2, CACHED, 1, HEAD_DIM), jnp.bfloat16)
    k_new, v_new = (jax.random.normal(k, (1, TOKENS, 1, HEAD_DIM), jnp.bfloat16) for k in keys[2:4])
    valid = jax.random.uniform(keys[4], (1, CACHED)) > 0.2
    mask = jnp.concatenate(
        [jnp.broadcast_to(valid[:, None], (1, TOKENS, CACHED)), jnp.ones((1, TOKENS, TOKENS), bool)], -1
    )
    return q, cache, k_new, v_new, mask


def xla_layer(q, cache, layer, k_new, v_new, mask):
    kv = LayerCache(cache, layer).at_layer()  # the layer's slice, as the model takes it
    k = jnp.concatenate([kv.k, k_new], axis=1)
    v = jnp.concatenate([kv.v, v_new], axis=1)
    return einsum_attention(q, k, v, mask)


def chained(layer_fn, layers: int):
    """jit of q -> the layers' attentions, each layer's output the next one's query."""

    @jax.jit
    def run(q, cache, k_new, v_new, mask):
        for layer in range(layers):
            q = layer_fn(q, cache, layer, k_new, v_new, mask)
        return q

    return run


def timed(fn, args, repeats: int) -> list[float]:
    for _ in range(min(5, repeats)):
        jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append((time.perf_counter() - start) * 1e6)
    return times


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=500)
    parser.add_argument("--keys", default="32,64,128,256", help="keys per program of the Pallas variants")
    parser.add_argument("--layers", type=int, default=LAYERS)
    parser.add_argument("--interpret", action="store_true",
                        help="run the kernels in Pallas's interpreter (a check on the CPU, not a timing)")
    parser.add_argument("--results", help="Markdown file to append the table to")
    args = parser.parse_args(argv)

    variants = {"xla": xla_layer}
    for keys in (int(k) for k in args.keys.split(",")):
        variants[f"pallas_{keys}"] = functools.partial(
            decode_attention, keys_per_block=keys, interpret=args.interpret
        )
    data = inputs(args.layers)
    q, cache, k_new, v_new, mask = data
    checked = args.layers - 1
    expected = np.asarray(xla_layer(q, cache, checked, k_new, v_new, mask), np.float32)
    rows, base = [], None
    for name, layer_fn in variants.items():
        error = np.abs(np.asarray(layer_fn(q, cache, checked, k_new, v_new, mask), np.float32) - expected).max()
        if error > TOLERANCE:
            raise SystemExit(f"{name}: one layer's output is {error:.3g} from xla's (tolerance {TOLERANCE})")
        times = timed(chained(layer_fn, args.layers), data, args.repeats)
        median, p95 = statistics.median(times), float(np.percentile(times, 95))
        base = median if base is None else base
        print(f"{name}: median {median:.1f} us, P95 {p95:.1f} us, max |diff| {error:.2e}", flush=True)
        rows.append([name, f"{median:.1f}", f"{p95:.1f}", f"{median / args.layers:.2f}", f"{median / base:.3f}", f"{error:.1e}"])
    publish(
        f"Cached attention of the action expert, {args.layers} layers chained, pi0.5 size, bf16"
        + (" (Pallas interpreter)" if args.interpret else ""),
        f"{provenance()}; batch 1, {TOKENS} query tokens x {HEADS} heads, 1 KV head of {HEAD_DIM}, "
        f"{CACHED} cached keys; {args.repeats} calls per variant, after {min(5, args.repeats)} of warm-up.",
        markdown_table(
            ["variant", "median us:", "P95 us:", "per layer us:", "ratio to xla:", "max abs diff:"], rows
        ),
        args.results,
    )


if __name__ == "__main__":
    main()
