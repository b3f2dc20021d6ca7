"""The prefill's gate/up product and GeGLU alone: cuBLAS and XLA's GeGLU (the `cublas` prefill)
against the Mosaic GPU kernel's tilings (`ravel_jax.models.geglu_gemm`, the `cublas_geglu`
prefill's).

At pi0.5 size (968 prefix tokens, D = 2048, F = 16384, bf16) each variant runs 17 layers in one
jit, each layer reading its slice of an 18-layer stack in place, as the prefill does (its last
layer's MLP feeds nothing that the KV cache keeps). `cublas` is gelu_tanh(x Wg) * (x Wu) as jnp
ops over the [gate | up] stack, compiled as the prefill is (Triton GEMMs off:
rolling.PREFILL_COMPILER_OPTIONS); `kernel_T` the kernel with tiling T (`geglu_gemm.Tiling.parse`,
'BxDxS[wW][cC][dN][pP]': c2 for clusters of 2 sharing x tiles, d1 for one MMA left in flight)
over the interleaved stack. Checked
first: each variant's last layer against float32 products and GeGLU, its error at most
ERROR_FACTOR times cublas's. Timed: the host clock around each call after warm-up, and on a GPU
the kernels' own time in a profiler trace (per layer, TFLOP/s, and the ratio to cublas, all
measured in the same run).

  python benchmarks/bench_geglu_gemm.py --tilings 64x64x4,64x64x4c2 --results benchmarks/RESULTS.md
  python benchmarks/bench_geglu_gemm.py --interpret --tokens 300 --width 256 --ffw 512 --layers 2
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import statistics

import jax
import jax.numpy as jnp
import numpy as np
from bench_decode_attention import timed
from bench_decode_gemms import gpu_us_per_call
from jax.experimental.pallas import mosaic_gpu as plgpu
from report import markdown_table, provenance, publish

from ravel_jax.models.geglu_gemm import Tiling, geglu_gemm, interleave_gate_up, tiling_for
from ravel_jax.rolling import PREFILL_COMPILER_OPTIONS

LAYERS, TOKENS, WIDTH, FFW = 17, 968, 2048, 16384
ERROR_FACTOR = 1.25  # a kernel's error against float32 may be this much cublas's


def inputs(tokens: int, width: int, ffw: int, layers: int, seed: int = 0):
    """x [T, D] bf16 and the [gate | up] stack [L + 1, D, 2F] bf16, scaled as a layer's."""
    kx, kw = jax.random.split(jax.random.key(seed))
    x = jax.random.normal(kx, (tokens, width)).astype(jnp.bfloat16)
    stack = (jax.random.normal(kw, (layers + 1, width, 2 * ffw)) * width**-0.5).astype(jnp.bfloat16)
    return x, stack


def cublas_layer(x, stack, layer):
    """The serving prefill's `cublas` MLP input, as gemma.FeedForward computes it over a
    [1, T, D] prefix (XLA runs cuBLAS on the layer's address in the stack; over [T, D] it fuses
    the GELU into cuBLAS's epilogue, writes the product twice and copies the layer out first)."""
    product = jnp.dot(x[None], jax.lax.dynamic_index_in_dim(stack, layer, keepdims=False))
    gate, up = jnp.split(product, 2, axis=-1)
    return (jax.nn.gelu(gate, approximate=True) * up)[0]


def every_layer(layer_fn, layers: int, **jit_options):
    """jit (with `jit_options`) of x, stack -> the outputs [T, F] of layers 0..L-1, each layer
    read in place by its index as the prefill's unrolled layers read theirs."""
    return jax.jit(lambda x, stack: tuple(layer_fn(x, stack, jnp.int32(i)) for i in range(layers)), **jit_options)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tilings", default="64x64x4,64x64x4c2",
                        help="the kernel's tilings, BxDxS[wW][cC][dN][pP] (Tiling.parse); the program count "
                        "where left out: one per SM of the device (tiling_for)")
    parser.add_argument("--repeats", type=int, default=100)
    parser.add_argument("--layers", type=int, default=LAYERS)
    parser.add_argument("--tokens", type=int, default=TOKENS)
    parser.add_argument("--width", type=int, default=WIDTH)
    parser.add_argument("--ffw", type=int, default=FFW)
    parser.add_argument("--interpret", action="store_true",
                        help="run the kernels in Pallas's GPU interpreter (a check on the CPU, not a timing)")
    parser.add_argument("--results", help="Markdown file to append the table to")
    args = parser.parse_args(argv)

    x, stack = inputs(args.tokens, args.width, args.ffw, args.layers)
    cublas = every_layer(cublas_layer, args.layers, compiler_options=PREFILL_COMPILER_OPTIONS["cublas"])
    variants = {"cublas": (cublas, stack)}
    interleaved = None
    for text in args.tilings.split(","):
        tiling = Tiling.parse(text)
        if "p" not in text:
            tiling = tiling_for(jax.devices()[0], tiling)
        if args.interpret:
            tiling = tiling._replace(programs=min(tiling.programs, 2 * tiling.cluster))
        if interleaved is None or interleaved[0] != tiling.block:
            interleaved = (tiling.block, interleave_gate_up(stack, tiling.block))
        variants[f"kernel_{text}"] = (every_layer(functools.partial(geglu_gemm, tiling=tiling), args.layers),
                                      interleaved[1])
    interpreted = (
        (lambda: plgpu.force_gpu_interpret_mode(plgpu.InterpretGPUParams())) if args.interpret else contextlib.nullcontext
    )
    last = args.layers - 1
    exact = np.asarray(cublas_layer(x.astype(jnp.float32), stack.astype(jnp.float32), last))
    flop = 2 * args.tokens * args.width * 2 * args.ffw
    rows, base, base_error = [], None, None
    for name, (fn, weights) in variants.items():
        with interpreted():
            got = np.asarray(fn(x, weights)[-1], np.float32)
            error = np.abs(got - exact).max()
            base_error = error if base_error is None else base_error
            if error > ERROR_FACTOR * base_error:
                raise SystemExit(
                    f"{name}: the last layer's error against float32 is {error:.3g}, over {ERROR_FACTOR}x "
                    f"cublas's {base_error:.3g}"
                )
            times = timed(fn, (x, weights), args.repeats)
            gpu = gpu_us_per_call(fn, (x, weights), min(args.repeats, 20))
        median, p95 = statistics.median(times), float(np.percentile(times, 95))
        per_layer = (median if gpu is None else gpu) / args.layers
        base = per_layer if base is None else base
        print(f"{name}: median {median:.1f} us, per layer {per_layer:.2f} us, error {error:.2e}", flush=True)
        rows.append([
            name, f"{median:.1f}", f"{p95:.1f}", "" if gpu is None else f"{gpu / args.layers:.2f}",
            f"{flop / per_layer / 1e6:.0f}", f"{per_layer / base:.3f}", f"{error:.1e}",
        ])
    pi05 = (args.tokens, args.width, args.ffw) == (TOKENS, WIDTH, FFW)
    publish(
        f"The prefill's gate/up product and GeGLU, {args.layers} layers, {'pi0.5 size' if pi05 else 'small'}, bf16"
        + (" (Pallas interpreter)" if args.interpret else ""),
        f"{provenance()}; {args.tokens} rows x D {args.width} -> F {args.ffw}; {args.repeats} calls per variant "
        f"after {min(5, args.repeats)} of warm-up, by the host clock (median, P95: the {args.layers} layers' call); "
        "GPU us per layer: the kernels' time in a profiler trace of up to 20 calls. TFLOP/s and the ratio: of the "
        "GPU time per layer (without a GPU, of the host median's). Error: the last layer's max abs error against "
        "float32.",
        markdown_table(
            ["variant", "median us:", "P95 us:", "GPU us per layer:", "TFLOP/s:", "ratio to cublas:", "error:"], rows
        ),
        args.results,
    )


if __name__ == "__main__":
    main()
