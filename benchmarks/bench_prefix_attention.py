"""The prefill's attention alone: XLA's einsums (openpi's) against the Mosaic GPU kernel's tilings.

At pi0.5's prefill (bf16, 968 tokens of 8 query heads, 1 KV head of 256, batch 1, the last 68
tokens padding as a short prompt leaves them), each variant runs 17 layers' attentions chained
in one jit (layer l's output is layer l + 1's query, so they run one after another, as in the
prefill, whose 18th layer needs only its keys and values):

  xla            `ravel_jax.models.gemma.einsum_attention` over the dense prefix mask (three
                 kernels: the float32 logits, the softmax, the PV product)
  mosaic_TILING  `ravel_jax.models.prefix_attention.prefix_attention` with
                 `Tiling.parse(TILING)` (keys a step x stages, w: compute warpgroups, u:
                 unstaggered), e.g. mosaic_64x3

Checked first: one layer's output of each variant against the einsums in float32, whose error
must stay within 1.25x openpi's own bf16 error. Timed: the host clock around each call with
`block_until_ready`, after warm-up; the table gives the median and P95 of the layers, the
median per layer and the ratio to xla, measured in the same run. On the CPU, --interpret runs
the kernels in Pallas's GPU interpreter (the form it runs, registers=False): a check, not a
timing.

  python benchmarks/bench_prefix_attention.py --tilings 64x2,64x3,64x2w2 --results benchmarks/RESULTS.md
"""

from __future__ import annotations

import argparse
import contextlib
import statistics

import jax
import jax.numpy as jnp
import numpy as np
from bench_decode_attention import timed
from jax.experimental.pallas import mosaic_gpu as plgpu
from report import markdown_table, provenance, publish

from ravel_jax.models.gemma import PrefixMask, einsum_attention
from ravel_jax.models.prefix_attention import Tiling, prefix_attention

LAYERS, TOKENS, HEADS, HEAD_DIM, PADDING = 17, 968, 8, 256, 68
OPENPI_ERROR_FACTOR = 1.25  # the kernel's error against float32 may be this much openpi's bf16 error


def inputs(tokens: int, heads: int, head_dim: int, seed: int = 0):
    """(q, k, v, valid) of one prefill layer: q scaled as the model scales it, the last
    min(PADDING, tokens // 4) tokens invalid."""
    keys = jax.random.split(jax.random.key(seed), 3)
    q = (jax.random.normal(keys[0], (1, tokens, heads, head_dim)) * head_dim**-0.5).astype(jnp.bfloat16)
    k, v = (jax.random.normal(key, (1, tokens, 1, head_dim)).astype(jnp.bfloat16) for key in keys[1:])
    valid = jnp.arange(tokens)[None] < tokens - min(PADDING, tokens // 4)
    return q, k, v, valid


def xla_layer(q, k, v, valid):
    return einsum_attention(q, k, v, PrefixMask(valid).dense(), token_major=True)


def chained(layer_fn, layers: int):
    """jit of q -> the layers' attentions over the same k and v, each output the next query."""

    @jax.jit
    def run(q, k, v, valid):
        for _ in range(layers):
            q = layer_fn(q, k, v, valid)
        return q

    return run


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tilings", default="64x2,64x3", help="the kernel's tilings, KxS[wW][u] (Tiling.parse)")
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--layers", type=int, default=LAYERS)
    parser.add_argument("--tokens", type=int, default=TOKENS)
    parser.add_argument("--heads", type=int, default=HEADS)
    parser.add_argument("--head-dim", type=int, default=HEAD_DIM)
    parser.add_argument("--interpret", action="store_true",
                        help="run the kernels in Pallas's GPU interpreter (a check on the CPU, not a timing)")
    parser.add_argument("--results", help="Markdown file to append the table to")
    args = parser.parse_args(argv)

    variants = {"xla": xla_layer}
    for text in args.tilings.split(","):
        tiling = Tiling.parse(text)
        variants[f"mosaic_{text}"] = (
            lambda q, k, v, valid, tiling=tiling: prefix_attention(q, k, v, valid, tiling=tiling, registers=not args.interpret)
        )
    interpreted = (
        (lambda: plgpu.force_gpu_interpret_mode(plgpu.InterpretGPUParams())) if args.interpret else contextlib.nullcontext
    )
    data = inputs(args.tokens, args.heads, args.head_dim)
    exact = np.asarray(xla_layer(*(a.astype(jnp.float32) if a.dtype == jnp.bfloat16 else a for a in data)))
    openpi_error = np.abs(np.asarray(xla_layer(*data), np.float32) - exact).max()
    rows, base = [], None
    for name, layer_fn in variants.items():
        with interpreted():
            error = np.abs(np.asarray(jax.jit(layer_fn)(*data), np.float32) - exact).max()
            if error > OPENPI_ERROR_FACTOR * openpi_error:
                raise SystemExit(
                    f"{name}: one layer's error against float32 is {error:.3g}, over {OPENPI_ERROR_FACTOR}x openpi's "
                    f"bf16 error {openpi_error:.3g}"
                )
            times = timed(chained(layer_fn, args.layers), data, args.repeats)
        median, p95 = statistics.median(times), float(np.percentile(times, 95))
        base = median if base is None else base
        print(f"{name}: median {median:.1f} us, P95 {p95:.1f} us, error {error:.2e}", flush=True)
        rows.append([
            name, f"{median:.1f}", f"{p95:.1f}", f"{median / args.layers:.2f}", f"{median / base:.3f}", f"{error:.1e}",
        ])
    pi05 = (args.tokens, args.heads, args.head_dim) == (TOKENS, HEADS, HEAD_DIM)
    publish(
        f"The prefill's attention, {args.layers} layers chained, {'pi0.5 size' if pi05 else 'small'}, bf16"
        + (" (Pallas interpreter)" if args.interpret else ""),
        f"{provenance()}; batch 1, {args.tokens} tokens x {args.heads} query heads, 1 KV head of {args.head_dim}, "
        f"the last {args.tokens - int(data[3].sum())} invalid; {args.repeats} calls per variant, after "
        f"{min(5, args.repeats)} of warm-up; error: one layer's max abs error against float32 einsums (openpi's bf16 "
        f"einsums: {openpi_error:.1e}).",
        markdown_table(["variant", "median us:", "P95 us:", "per layer us:", "ratio to xla:", "error:"], rows),
        args.results,
    )


if __name__ == "__main__":
    main()
