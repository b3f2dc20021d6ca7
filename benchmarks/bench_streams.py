"""Do independent products run beside a chain of dependent ones in XLA's CUDA graph?

The rolling step's adaRMS modulations (226 MB of weights at pi0.5 size) depend on the
conditioning only, while its layers are a chain of latency-bound kernels. This measures, on a
stand-in of the same shape, whether XLA overlaps the two: a chain of `--chain` dependent
[16, 1024] x [1024, 1024] products (each feeding tanh into the next), and `--layers` products of
[16, 1024] x [1024, 6144] (bf16), product l added to the chain at segment l. Variants: the
modulation products as one GEMM before the chain (the step's form before spare_products),
one GEMM per layer, each on XLA's own stream schedule or the command buffer's CONCURRENT
scheduling mode, or on a second stream (`compute_on("gpu_stream:1")` with
xla_gpu_experimental_stream_annotation). The chain alone and the products alone are the
bounds: full overlap would put a variant at the chain's time.

  python benchmarks/bench_streams.py --results benchmarks/RESULTS.md
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental.compute_on import compute_on
from report import markdown_table, provenance, publish

STREAM = {"xla_gpu_experimental_stream_annotation": True}
CONCURRENT = {"xla_gpu_command_buffer_scheduling_mode": "CONCURRENT"}
VARIANTS = (  # label, how the products are made, compile options
    ("chain alone", "none", None),
    ("products alone (one GEMM)", "alone", None),
    ("chain after one GEMM", "one", None),
    ("chain with a GEMM per layer", "per_layer", None),
    ("chain with a GEMM per layer, CONCURRENT", "per_layer", CONCURRENT),
    ("chain after one GEMM, CONCURRENT", "one", CONCURRENT),
    ("chain with a GEMM per layer on stream 1", "stream", STREAM),
    ("chain with a GEMM per layer on stream 1, CONCURRENT", "stream", {**STREAM, **CONCURRENT}),
    ("chain alone, CONCURRENT", "none", CONCURRENT),
)


def program(products: str, chain: int, layers: int):
    """f(x [16, 1024], ws [chain, 1024, 1024], big [layers, 1024, 6144]) for one variant."""
    segment = chain // layers
    second_stream = compute_on(compute_type="gpu_stream:1", out_memory_spaces=jax.memory.Space.Device)

    def run_chain(x, ws, added):
        h = x
        for i in range(chain):
            if added is not None and i % segment == 0 and i // segment < layers:
                h = h + added[i // segment][:, : h.shape[1]]
            h = jnp.tanh(h @ ws[i])
        return h

    def f(x, ws, big):
        if products == "none":
            return run_chain(x, ws, None)
        if products == "alone":
            return jnp.einsum("md,ldn->lmn", x, big)
        if products == "one":
            made = jnp.einsum("md,ldn->lmn", x, big)
            return run_chain(x, ws, [made[l] for l in range(layers)])
        if products == "per_layer":
            return run_chain(x, ws, [x @ big[l] for l in range(layers)])
        if products == "stream":
            product = second_stream(lambda x, b: x @ b)
            return run_chain(x, ws, [product(x, big[l]) for l in range(layers)])
        raise ValueError(f"unknown products {products!r}")

    return f


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--chain", type=int, default=108, help="dependent products (the step's layer kernels)")
    parser.add_argument("--layers", type=int, default=18)
    parser.add_argument("--repeats", type=int, default=300)
    parser.add_argument("--width", type=int, default=1024)
    parser.add_argument("--results", help="Markdown file to append the table to")
    args = parser.parse_args(argv)
    if args.chain < args.layers:
        raise SystemExit(f"--chain ({args.chain}) must be at least --layers ({args.layers})")
    keys = jax.random.split(jax.random.key(0), 3)
    d = args.width
    x = jax.random.normal(keys[0], (16, d), jnp.bfloat16)
    ws = jax.random.normal(keys[1], (args.chain, d, d), jnp.bfloat16) * 0.03
    big = jax.random.normal(keys[2], (args.layers, d, 6 * d), jnp.bfloat16) * 0.03
    rows = []
    for label, products, options in VARIANTS:
        f = jax.jit(program(products, args.chain, args.layers), compiler_options=options)
        out = jax.block_until_ready(f(x, ws, big))
        for _ in range(30):
            jax.block_until_ready(f(x, ws, big))
        times = []
        for _ in range(args.repeats):
            start = time.perf_counter()
            jax.block_until_ready(f(x, ws, big))
            times.append(time.perf_counter() - start)
        total = float(jnp.sum(jnp.abs(out.astype(jnp.float32))))
        rows.append((label, f"{np.median(times) * 1e3:.3f}", f"{np.percentile(times, 95) * 1e3:.3f}", f"{total:.6e}"))
        print(label, rows[-1][1], "ms", flush=True)
    megabytes = big.size * 2 / 1e6
    publish(
        f"Independent products beside a dependent chain in one CUDA graph ({args.chain} products, "
        f"{args.layers} of {megabytes:.3g} MB in all)",
        f"{provenance()}; median and P95 of {args.repeats} calls, each waited for. The variants with the "
        "products in the chain sum the same.",
        markdown_table(["variant", "median ms", "P95 ms", "output sum"], rows),
        args.results,
    )


if __name__ == "__main__":
    main()
