"""What a grid-wide barrier costs inside one Mosaic GPU kernel of one program per SM.

The rolling step's layer is 6 kernels (benchmarks/RESULTS.md: 38 us a layer on an H200 for
about 47 MB, 1.2 TB/s). A persistent kernel that streams a layer's weights across its products
would replace the kernel boundaries by barriers between the layer's phases (q/k/v, attention,
output, MLP): about 5 a layer, 90 a step. Whether that can pay depends on what one barrier
costs, which this measures before any such kernel is written.

Each variant is one kernel of P programs (`--programs`, default one per SM of the card) that
passes B barriers in a row (B in `--barriers`) and then writes one row each. Two barriers:

  master  programs other than 0 signal `arrive` and wait on barrier b's `release[b % 2]`;
          program 0 waits for P - 1 arrivals (decrementing `arrive` back to 0) and signals
          that release P - 1 times: two round trips through L2 a barrier. (With one release
          semaphore a program already at barrier b + 1 could take a token meant for a slower
          one still at b, and the two would wait on each other.)
  flat    every program signals `count` and waits for it to reach P (b + 1) without
          decrementing: one round trip. Nothing takes `count` back to 0: Pallas zero-fills a
          kernel's global semaphores (`pl.get_global`) before each call.

On an H200 (benchmarks/RESULTS.md, "part GB") the flat barrier cost 0.84 us and the master
37 us: its 131 waiters each take a token by an atomic decrement of one word, one after another.

Timed: the kernels' GPU time in a profiler trace (`--calls` calls), and the cost of one barrier
as the slope between the smallest and largest B. Without a GPU the kernels are lowered for CUDA
only (Mosaic GPU's interpreter has no semaphores across programs), and nothing is timed.

  python benchmarks/bench_grid_barrier.py --results benchmarks/RESULTS.md
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
from bench_decode_gemms import gpu_us_per_call
from jax.experimental import pallas as pl
from jax.experimental.pallas import mosaic_gpu as plgpu
from report import markdown_table, provenance, publish

KINDS = ("master", "flat")
ROW = 128  # floats each program writes


def _master_barrier(arrive, release, programs: int, program) -> None:
    """Barrier b of the master kind, `release` being release[b % 2]."""

    @pl.when(program != 0)
    def _():
        plgpu.semaphore_signal(arrive, 1, memory_scope="gpu")
        plgpu.semaphore_wait(release, 1, memory_scope="gpu")

    @pl.when(program == 0)
    def _():
        plgpu.semaphore_wait(arrive, programs - 1, memory_scope="gpu")
        plgpu.semaphore_signal(release, programs - 1, memory_scope="gpu")


def barrier_kernel(kind: str, programs: int, barriers: int):
    """A jitted kernel over x [programs, ROW] float32 -> x + 1 that first passes `barriers`
    barriers of `kind` across its `programs` programs."""
    if kind not in KINDS:
        raise ValueError(f"barrier kind {kind!r} is not one of {KINDS}")
    if programs < 2:
        raise ValueError(f"a barrier needs at least 2 programs, got {programs}")

    def kernel(x_ref, out_ref):
        arrive = pl.get_global(plgpu.SemaphoreType.REGULAR((1,))).at[0]
        release = pl.get_global(plgpu.SemaphoreType.REGULAR((2,)))
        count = pl.get_global(plgpu.SemaphoreType.REGULAR((1,))).at[0]
        program = jax.lax.axis_index("program")

        def body(b, carry):
            if kind == "master":
                _master_barrier(arrive, release.at[b % 2], programs, program)
            else:
                plgpu.semaphore_signal(count, 1, memory_scope="gpu")
                plgpu.semaphore_wait(count, programs * (b + 1), decrement=False, memory_scope="gpu")
            return carry

        jax.lax.fori_loop(0, barriers, body, 0)
        out_ref[program] = x_ref[program] + 1.0

    return jax.jit(
        plgpu.kernel(
            kernel, out_type=jax.ShapeDtypeStruct((programs, ROW), jnp.float32), grid=(programs,),
            grid_names=("program",),
        )
    )


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--kinds", default=",".join(KINDS))
    parser.add_argument("--barriers", default="0,1,10,100,1000", help="comma-separated barrier counts")
    parser.add_argument("--programs", type=int, help="programs (default: the card's SMs; 132 without a GPU)")
    parser.add_argument("--calls", type=int, default=20, help="calls in the profiler trace")
    parser.add_argument("--results", help="Markdown file to append the table to")
    args = parser.parse_args(argv)
    kinds = args.kinds.split(",")
    counts = sorted({int(b) for b in args.barriers.split(",")})
    if len(counts) < 2:
        parser.error("--barriers needs at least two counts for a slope")
    on_gpu = jax.default_backend() == "gpu"
    programs = args.programs or (jax.devices()[0].core_count if on_gpu else 132)
    x = jnp.zeros((programs, ROW), jnp.float32)

    rows = []
    for kind in kinds:
        times = {}
        for barriers in counts:
            kernel = barrier_kernel(kind, programs, barriers)
            if not on_gpu:
                kernel.trace(x).lower(lowering_platforms=("cuda",))
                rows.append([kind, barriers, "lowered", ""])
                print(f"{kind} {barriers}: lowered for CUDA", flush=True)
                continue
            out = jax.block_until_ready(kernel(x))
            if not bool(jnp.all(out == 1.0)):
                raise SystemExit(f"{kind} with {barriers} barriers: wrong output")
            jax.block_until_ready(kernel(x))  # a second call starts from zeroed semaphores and passes
            times[barriers] = gpu_us_per_call(kernel, (x,), args.calls)
            rows.append([kind, barriers, f"{times[barriers]:.2f}", ""])
            print(f"{kind} {barriers}: {times[barriers]:.2f} us", flush=True)
        if times:
            low, high = counts[0], counts[-1]
            rows[-1][3] = f"{(times[high] - times[low]) / (high - low):.3f}"
    publish(
        f"A grid-wide barrier in one Mosaic GPU kernel, {programs} programs",
        f"{provenance()}; GPU us: the kernel's time in a profiler trace of {args.calls} calls; "
        f"us a barrier: the slope from {counts[0]} to {counts[-1]} barriers (on each kind's last row).",
        markdown_table(["barrier", "barriers:", "GPU us a call:", "us a barrier:"], rows),
        args.results,
    )


if __name__ == "__main__":
    main()
