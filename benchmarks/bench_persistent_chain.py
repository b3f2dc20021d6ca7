"""Chained decode products as one kernel each against one persistent Mosaic GPU kernel for all.

Why: at 10-16 token rows a decode product reads a whole weight matrix to make a few rows, and a
kernel of a few microseconds does not stream it at the card's bandwidth. On an H200
(benchmarks/RESULTS.md, "a Mosaic GPU decode product launched early") one 16 MB product
took 9.0 us as a Mosaic kernel and 8.9 as XLA's GEMM, 1.85 TB/s of the card's 4.8. Launching
each kernel early with its weights prefetched into L2 made the chains slower. A grid-wide
barrier costs 0.84 us. So this measures whether one persistent kernel can stream the weights of
a whole chain of products through each SM's ring of shared memory, with the barrier between
products gating only the activations.

The chain: L products x_{l+1} = (x_l @ W_l)[:, :K], x_0 [16, K], W_l [K, N] (N >= K; the
MLP's first product at pi0.5 size, K = 1024, N = 8192). The Mosaic kernels swap the MMA's
roles (swap-AB): the weights are stored transposed, W^T [L, N, K], a program's 64 weight rows
are the MMA's M and the 16 token rows its N, out^T [N, 16] = W^T @ x^T, and the activations
are carried transposed ([features, 16]).

  xla         XLA's dots, one GEMM a product;
  kernels     one swap-AB kernel a product (`swapped_product`): N / 64 programs, each streaming
              its 64 rows of W^T through `depth`-deep steps, `stages` of them in flight;
  persistent  one kernel for the chain (`persistent_chain`): the same N / 64 programs, each
              looping over the layers. A layer's weight loads are issued before its barrier
              (they wait on nothing); its barrier (a flat count, `bench_grid_barrier`'s) waits
              for every program to have written the layer before, then the program loads x^T
              (its first K rows) and runs its MMAs;
  persistent, loads warpgroup  the same with a second warpgroup that streams the weights of
              every layer through the ring (`persistent_chain_ws`), so that their loads do not
              stop while the compute warpgroup stores a layer and waits at its barrier.

Printed: the wall per call (polled ready, median and P95), the GPU span (first kernel's start to
last kernel's end) and busy time (the union of the kernels' times) over a profile of
`--profile-calls` calls, the weights' bytes over the busy time, and
each variant's largest difference to XLA's output relative to its largest value. Without a GPU
the kernels are lowered for CUDA only (the interpreter has no semaphores across programs).

  python benchmarks/bench_persistent_chain.py --tilings 256x4,128x6 --results benchmarks/RESULTS.md
"""

from __future__ import annotations

import argparse
import functools
import re
import tempfile

import jax
import jax.numpy as jnp
import numpy as np
from bench_rolling import timed
from jax import lax
from jax.experimental import pallas as pl
from jax.experimental.pallas import mosaic_gpu as plgpu
from profile_rolling import busy_time_us, call_runs, gpu_kernel_events, run_span_us
from report import markdown_table, provenance, publish

from ravel_jax.ready import spin_until_ready

BLOCK = 64  # weight rows per program: the warpgroup MMA's M
ROWS = 16  # token rows, the MMA's N (10 at pi0.5's batch 1, zero rows past them)


def parse_tiling(text: str) -> tuple[int, int]:
    """'DxS' -> (depth, stages), S at least 2 (each step's buffer is released a step late, so
    that its MMA may still run as the next step's loads are issued)."""
    match = re.fullmatch(r"(\d+)x(\d+)", text)
    if match is None:
        raise ValueError(f"tiling {text!r} is not DEPTHxSTAGES (e.g. 256x4)")
    if int(match[2]) < 2:
        raise ValueError(f"tiling {text!r}: the kernels need at least 2 stages")
    return int(match[1]), int(match[2])


def _compiler_params():
    return plgpu.CompilerParams(lowering_semantics=plgpu.LoweringSemantics.Warpgroup)


def _check(k: int, n: int, depth: int, what: str) -> None:
    if n % BLOCK or k % depth:
        raise ValueError(f"{what}: N = {n} must be a multiple of {BLOCK} and K = {k} of the depth {depth}")


def swapped_product(xt: jax.Array, wt: jax.Array, layer: int, *, depth: int, stages: int) -> jax.Array:
    """(W_layer^T @ x^T) [N, R] for xt [Kx, R] (its first K rows read) and wt [L, N, K]."""
    _, r = xt.shape
    _, n, k = wt.shape
    _check(k, n, depth, "swapped_product")

    def body(xt_gmem, wt_gmem, out_gmem):
        j = lax.axis_index("n")

        def product(acc):
            plgpu.emit_pipeline(
                lambda _, w_smem, x_smem: plgpu.wgmma(acc, w_smem, x_smem),
                grid=(k // depth,),
                in_specs=[
                    plgpu.BlockSpec((BLOCK, depth), lambda s: (0, s), delay_release=1),
                    plgpu.BlockSpec((depth, r), lambda s: (s, 0), delay_release=1),
                ],
                max_concurrent_steps=stages,
            )(wt_gmem.at[layer, pl.ds(j * BLOCK, BLOCK)], xt_gmem.at[pl.ds(0, k)])
            return acc[...]

        value = pl.run_scoped(product, plgpu.ACC((BLOCK, r)))

        @functools.partial(pl.run_scoped, o_smem=plgpu.SMEM((BLOCK, r), out_gmem.dtype))
        def _(o_smem):
            o_smem[...] = value.astype(o_smem.dtype)
            plgpu.commit_smem()
            plgpu.copy_smem_to_gmem(o_smem, out_gmem.at[pl.ds(j * BLOCK, BLOCK)])
            plgpu.wait_smem_to_gmem(0, wait_read_only=True)

    return plgpu.kernel(
        body, out_type=jax.ShapeDtypeStruct((n, r), xt.dtype), grid=(n // BLOCK,), grid_names=("n",),
        compiler_params=_compiler_params(),
    )(xt, wt)


def _check_chain(xt0, wt, depth: int, barrier: bool, what: str) -> int:
    """The programs of a persistent chain over xt0 [K, R] and wt [L, N, K]: N / 64, all resident
    at once (one an SM)."""
    k, r = xt0.shape
    _, n, k2 = wt.shape
    _check(k2, n, depth, what)
    if k2 != k or n < k:
        raise ValueError(f"{what}: x^T is [{k}, {r}], the weights [L, {n}, {k2}]: need K = {k2} <= N")
    programs = n // BLOCK
    cores = getattr(jax.devices()[0], "core_count", None)
    if barrier and cores and programs > cores:
        # a program not yet resident would never arrive, and the others would wait for it forever
        raise ValueError(f"{what}: {programs} programs need as many SMs at once; the GPU has {cores}")
    return programs


def _load_x(xt0_gmem, out_gmem, x_smem, arrived, layer, k: int) -> None:
    """Layer `layer`'s x^T into x_smem: xt0, or the first K rows of the layer before's product."""
    @pl.when(layer == 0)
    def _():
        plgpu.copy_gmem_to_smem(xt0_gmem, x_smem, arrived)

    @pl.when(layer > 0)
    def _():
        plgpu.copy_gmem_to_smem(out_gmem.at[layer - 1, pl.ds(0, k)], x_smem, arrived)

    plgpu.barrier_wait(arrived)


def _store_and_signal(value, o_smem, out_gmem, layer, j, written) -> None:
    """Program j's rows of layer `layer`'s product into GMEM, then (with a barrier) its arrival."""
    o_smem[...] = value.astype(o_smem.dtype)
    plgpu.commit_smem()
    plgpu.copy_smem_to_gmem(o_smem, out_gmem.at[layer, pl.ds(j * BLOCK, BLOCK)])
    plgpu.wait_smem_to_gmem(0, wait_read_only=False)  # in GMEM before the arrival
    if written is not None:
        plgpu.semaphore_signal(written, 1, memory_scope="gpu")


def _chain_kernel(body, xt0, rows, layers: int, scratch=(), **threads):
    """The persistent kernel of `body`(xt0, the weight rows [L N, K], out [L, N, R], x_smem [K, R],
    o_smem [64, R], x's barrier, *scratch) over N / 64 programs."""
    (k, r), n = xt0.shape, rows.shape[0] // layers
    return plgpu.kernel(
        body,
        out_type=jax.ShapeDtypeStruct((layers, n, r), xt0.dtype),
        scratch_types=[
            plgpu.SMEM((k, r), xt0.dtype), plgpu.SMEM((BLOCK, r), xt0.dtype), plgpu.Barrier(num_arrivals=1),
            *scratch,
        ],
        grid=(n // BLOCK,),
        grid_names=("n",),
        compiler_params=_compiler_params(),
        **threads,
    )(xt0, rows)


def persistent_chain(xt0: jax.Array, wt: jax.Array, *, depth: int, stages: int, barrier: bool = True) -> jax.Array:
    """Every layer's product [L, N, R] of the chain from xt0 [K, R] over wt [L, N, K] (layer
    l + 1 reads layer l's first K rows), in one kernel of N / 64 programs, all resident at once
    (one an SM: 128 at pi0.5's 8,192 columns, of an H100 SXM's or H200's 132). `barrier=False`
    leaves the grid barriers out: right only for a single program (N = 64), which is how the
    interpreter, which has no semaphores across programs, checks the rest of the kernel."""
    k, r = xt0.shape
    layers, n, _ = wt.shape
    programs = _check_chain(xt0, wt, depth, barrier, "persistent_chain")
    steps = k // depth
    rows = wt.reshape(layers * n, k)  # program j's rows of layer l: block l * programs + j

    def body(xt0_gmem, w_gmem, out_gmem, x_smem, o_smem, x_arrived):
        j = lax.axis_index("n")
        written = pl.get_global(plgpu.SemaphoreType.REGULAR((1,))).at[0] if barrier else None

        def layer_body(layer, carry):
            def product(acc):
                def step(index, w_smem):
                    (s,) = index

                    @pl.when(s == 0)  # by now the pipeline has issued this layer's first weight loads
                    def _():
                        if barrier:  # every program has written layer - 1: P arrivals a layer
                            plgpu.semaphore_wait(written, programs * layer, decrement=False, memory_scope="gpu")
                        _load_x(xt0_gmem, out_gmem, x_smem, x_arrived, layer, k)

                    plgpu.wgmma(acc, w_smem, x_smem.at[pl.ds(s * depth, depth)])
                    plgpu.wgmma_wait(0)

                plgpu.emit_pipeline(
                    step,
                    grid=(steps,),
                    in_specs=[plgpu.BlockSpec((BLOCK, depth), lambda s: (layer * programs + j, s))],
                    max_concurrent_steps=stages,
                )(w_gmem)
                return acc[...]

            value = pl.run_scoped(product, plgpu.ACC((BLOCK, r)))
            _store_and_signal(value, o_smem, out_gmem, layer, j, written)
            return carry

        lax.fori_loop(0, layers, layer_body, 0)

    return _chain_kernel(body, xt0, rows, layers)


def persistent_chain_ws(xt0: jax.Array, wt: jax.Array, *, depth: int, stages: int, barrier: bool = True) -> jax.Array:
    """`persistent_chain` with a warpgroup of its own for the weights: it streams every layer's
    steps into a ring of `stages` slots, each slot's next load waiting only until the compute
    warpgroup has consumed it, so that the loads run on across the layers' stores and barriers
    (in `persistent_chain` a layer's loads are issued when the layer before has been stored)."""
    k, r = xt0.shape
    layers, n, _ = wt.shape
    programs = _check_chain(xt0, wt, depth, barrier, "persistent_chain_ws")
    steps = k // depth
    rows = wt.reshape(layers * n, k)

    def body(xt0_gmem, w_gmem, out_gmem, x_smem, o_smem, x_arrived, w_smem, loaded, consumed):
        j = lax.axis_index("n")
        written = pl.get_global(plgpu.SemaphoreType.REGULAR((1,))).at[0] if barrier else None

        @pl.when(lax.axis_index("wg") == 1)
        def _():
            def issue(g, carry):
                slot = g % stages

                @pl.when(g >= stages)
                def _():
                    plgpu.barrier_wait(consumed.at[slot])

                block = (g // steps) * programs + j
                plgpu.copy_gmem_to_smem(
                    w_gmem.at[pl.ds(block * BLOCK, BLOCK), pl.ds((g % steps) * depth, depth)],
                    w_smem.at[slot], loaded.at[slot],
                )
                return carry

            lax.fori_loop(0, layers * steps, issue, 0)
            # the last loads' consumptions: every arrival is waited for before the barriers go
            for g in range(max(layers * steps - stages, 0), layers * steps):
                plgpu.barrier_wait(consumed.at[g % stages])

        @pl.when(lax.axis_index("wg") == 0)
        def _():
            def layer_body(layer, carry):
                if barrier:
                    plgpu.semaphore_wait(written, programs * layer, decrement=False, memory_scope="gpu")
                _load_x(xt0_gmem, out_gmem, x_smem, x_arrived, layer, k)

                def product(acc):
                    def step(s, c):
                        slot = (layer * steps + s) % stages
                        plgpu.barrier_wait(loaded.at[slot])
                        plgpu.wgmma(acc, w_smem.at[slot], x_smem.at[pl.ds(s * depth, depth)])
                        plgpu.wgmma_wait(0)
                        plgpu.barrier_arrive(consumed.at[slot])
                        return c

                    lax.fori_loop(0, steps, step, 0)
                    return acc[...]

                value = pl.run_scoped(product, plgpu.ACC((BLOCK, r)))
                _store_and_signal(value, o_smem, out_gmem, layer, j, written)
                return carry

            lax.fori_loop(0, layers, layer_body, 0)

    ring = [
        plgpu.SMEM((stages, BLOCK, depth), wt.dtype),
        plgpu.Barrier(num_arrivals=1, num_barriers=stages),
        plgpu.Barrier(num_arrivals=1, num_barriers=stages),
    ]
    return _chain_kernel(body, xt0, rows, layers, ring, num_threads=2, thread_name="wg")


def xla_chain(x, w, wt):
    """x [R, K] through the chain with XLA's dots over w [L, K, N] -> [R, K]."""
    k = x.shape[1]
    for layer in range(w.shape[0]):
        x = jnp.dot(x, w[layer], preferred_element_type=jnp.float32).astype(x.dtype)[:, :k]
    return x


def kernels_chain(x, w, wt, *, depth: int, stages: int):
    k = x.shape[1]
    xt = x.T
    for layer in range(wt.shape[0]):
        xt = swapped_product(xt, wt, layer, depth=depth, stages=stages)
    return xt[:k].T


def persistent(x, w, wt, *, depth: int, stages: int, chain=persistent_chain):
    k = x.shape[1]
    return chain(x.T, wt, depth=depth, stages=stages)[-1, :k].T


def per_call_us(events: list[dict], calls: int) -> tuple[float, float]:
    """The medians over `calls` profiled calls (`call_runs`) of each call's GPU span
    (`run_span_us`) and of its kernels' busy time (the union of their intervals), in us."""
    runs = call_runs(events, calls)
    return float(np.median([run_span_us(run) for run in runs])), float(np.median([busy_time_us(run) for run in runs]))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--layers", type=int, default=18)
    parser.add_argument("--width", type=int, default=1024, help="K, the activations' features")
    parser.add_argument("--columns", type=int, default=8192, help="N, each product's output features")
    parser.add_argument("--tilings", default="256x4,128x6", help="comma-separated DEPTHxSTAGES of the Mosaic kernels")
    parser.add_argument("--repeats", type=int, default=300)
    parser.add_argument("--profile-calls", type=int, default=20)
    parser.add_argument("--results", help="Markdown file to append the table to")
    args = parser.parse_args(argv)
    tilings = [parse_tiling(t) for t in args.tilings.split(",")]
    on_gpu = jax.default_backend() == "gpu"

    kx, kw = jax.random.split(jax.random.key(0))
    x = jax.random.normal(kx, (ROWS, args.width)).astype(jnp.bfloat16)
    w = (jax.random.normal(kw, (args.layers, args.width, args.columns)) / np.sqrt(args.width)).astype(jnp.bfloat16)
    wt = jnp.swapaxes(w, 1, 2).copy()
    weight_bytes = w.size * w.dtype.itemsize
    variants = {"xla": xla_chain}
    for depth, stages in tilings:
        variants[f"kernels {depth}x{stages}"] = functools.partial(kernels_chain, depth=depth, stages=stages)
        variants[f"persistent {depth}x{stages}"] = functools.partial(persistent, depth=depth, stages=stages)
        variants[f"persistent, loads warpgroup {depth}x{stages}"] = functools.partial(
            persistent, depth=depth, stages=stages, chain=persistent_chain_ws
        )

    rows, reference = [], None
    for name, chain in variants.items():
        fn = jax.jit(chain)
        if not on_gpu:
            fn.trace(x, w, wt).lower(lowering_platforms=("cuda",))
            rows.append([name, "lowered", "", "", "", "", "", ""])
            print(f"{name}: lowered for CUDA", flush=True)
            continue
        out = np.asarray(fn(x, w, wt).astype(jnp.float32))
        reference = out if reference is None else reference
        difference = float(np.max(np.abs(out - reference)) / np.max(np.abs(reference)))
        walls = timed(lambda: spin_until_ready(fn(x, w, wt)), args.repeats, warmup=10)
        trace_dir = tempfile.mkdtemp()
        with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
            for _ in range(args.profile_calls):
                jax.block_until_ready(fn(x, w, wt))
        events = gpu_kernel_events(trace_dir)
        span, busy = per_call_us(events, args.profile_calls)
        rows.append([
            name, f"{np.median(walls):.3f}", f"{np.percentile(walls, 95):.3f}", f"{span:.1f}", f"{busy:.1f}",
            f"{len(events) / args.profile_calls:.0f}", f"{weight_bytes / busy / 1e6:.2f}", f"{difference:.1e}",
        ])
        print(" | ".join(rows[-1]), flush=True)
    publish(
        f"Chained decode products: one kernel each against one persistent kernel, {args.layers} layers",
        f"{provenance()}; x [{ROWS}, {args.width}] @ W [{args.width}, {args.columns}] a layer, bf16, the next "
        f"layer reading the first {args.width} columns ({weight_bytes / 1e6:.0f} MB of weights a call); wall: "
        f"median and P95 of {args.repeats} calls polled ready; GPU span (a call's first kernel's start to its "
        f"last kernel's end) and busy (the union of its kernels' times): medians over a profile of "
        f"{args.profile_calls} calls; TB/s: the weights over busy; difference: the largest to XLA's output "
        f"over its largest value.",
        markdown_table(
            ["chain", "wall ms:", "P95 ms:", "GPU span us:", "busy us:", "kernels:", "TB/s:", "difference:"], rows
        ),
        args.results,
    )


if __name__ == "__main__":
    main()
