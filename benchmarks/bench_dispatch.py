"""Where a jitted call's host time goes: its argument leaves, or its kernels.

A rolling step's wall time is the host's dispatch (the call's return) followed by the GPU's
work: on an H100 0.11 to 0.46 ms of dispatch, depending on the machine, before 0.82 ms of
kernels (benchmarks/RESULTS.md, parts R and M). Whether that dispatch grows with the call's
argument leaves (the step takes its parameters, state and context as 58 arrays) or with the
kernels of its CUDA graph (139) decides the lever: fewer leaves, or a step split into
executables whose dispatches overlap the GPU's work on the one before. Each variant here is
timed as the step is, each call's outputs freed before the next:

  rolling_step     the step itself (pi0.5 size, bf16, serving layout, --attention), over the
                   whole params
  rolling_step_step_params   the same over `RollingPolicy.step_params` (the part it reads)
  step_args_noop   one kernel over the step's arguments (x + 1 of the state's buffer)
  one_arg_noop     one kernel over one small array
  chain_N          N small matrix products in a row over one small array, each its own kernel
                   (for N in --chains)

A second table gives the step's tails over its step_params (P50, P95, P99, max of
--tail-repeats calls) of dispatch and wall time: as started, with Python's garbage collector
stopped (`gc.disable`), with it stopped and the calling thread pinned to one CPU, and with the
result waited for by polling `is_ready()` instead of blocking in `block_until_ready`, bare or
as the action loop polls (`spin_until_ready`, the GIL yielded between polls), to tell how much
of a slow call is the host's and what of the host's (on an H100, polled, the step's next
dispatch took 0.12 ms against 0.31 blocked: a sleeping thread's core goes idle). The hosts take
turns over --tail-rounds rounds.

  python benchmarks/bench_dispatch.py --attention pallas_layers --results benchmarks/RESULTS.md
"""

from __future__ import annotations

import argparse
import gc
import os
import statistics

import jax
import jax.numpy as jnp
import numpy as np
from bench_rolling import benchmark_policy, dispatch_and_wall, size_label
from count_kernels import count_launches, parse_computations
from report import markdown_table, provenance, publish

from ravel_jax.models.serving import ATTENTION_IMPLEMENTATIONS
from ravel_jax.ready import spin_until_ready
from ravel_jax.rolling import temporal_offset


def matmul_chain(n: int):
    """x [16, 128] through n products with 128 x 128 matrices, each its own kernel (a product
    does not fuse into the next)."""

    def chain(x, w):
        for _ in range(n):
            x = jnp.tanh(x @ w)
        return x

    return jax.jit(chain)


def timed(call, repeats: int, wait=jax.block_until_ready) -> tuple[list[float], list[float]]:
    """Milliseconds of the host's dispatch and of the wall time (until `wait` returns) of
    `repeats` calls after 10 of warm-up (`dispatch_and_wall`), each call's outputs freed before
    the next."""
    dispatch_and_wall(call, 10, wait=wait)
    dispatches, walls, _ = dispatch_and_wall(call, repeats, wait=wait)
    return dispatches, walls


def poll_until_ready(out) -> None:
    """Waits for every array of `out` by polling `is_ready()`, never blocking."""
    leaves = jax.tree.leaves(out)
    while not all(leaf.is_ready() for leaf in leaves):
        pass


def tails(values: list[float]) -> list[str]:
    """P50, P95, P99 and max of `values`, formatted."""
    return [f"{v:.3f}" for v in (*np.percentile(values, [50, 95, 99]), max(values))]


def kernels_of(jitted, *args) -> int:
    """Kernel launches per call of `jitted` on `args` (count_kernels' count of its HLO)."""
    computations, entry = parse_computations(jitted.lower(*args).compile().as_text())
    return sum(count_launches(computations, entry).values())


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--attention", choices=ATTENTION_IMPLEMENTATIONS, default="pallas_layers")
    parser.add_argument("--chains", default="1,35,139", help="the chain_N variants' N, comma-separated")
    parser.add_argument("--repeats", type=int, default=300)
    parser.add_argument("--tail-repeats", type=int, default=2000, help="the step's calls for its tails")
    parser.add_argument("--tail-rounds", type=int, default=5, help="rounds of the tails' hosts in turns")
    parser.add_argument("--small", action="store_true", help="fixture-size model (CPU smoke run)")
    parser.add_argument("--results", help="Markdown file to append the table to")
    args = parser.parse_args(argv)
    if args.tail_rounds < 1 or args.tail_repeats % args.tail_rounds:
        parser.error(f"--tail-repeats {args.tail_repeats} must be a multiple of --tail-rounds {args.tail_rounds}")

    policy, obs = benchmark_policy("serving", args.attention, args.small)
    context = jax.block_until_ready(policy.encode_context(policy.params, obs))
    delta = temporal_offset(jnp.array([3]), 10)
    carry = {"state": policy.init_state(jax.random.key(0), 1)}

    step_params = policy.step_params(policy.params)

    def step(params):
        actions, carry["state"] = policy.rolling_step(params, carry["state"], context, delta, obs.state)
        return actions

    step_args = lambda params=policy.params: (params, carry["state"], context, delta, obs.state)  # noqa: E731
    step_leaves = len(jax.tree.leaves(step_args()))
    noop = jax.jit(lambda params, state, context, delta, robot_state: state.x + 1)
    one_arg = jax.jit(lambda x: x + 1)
    x, w = jnp.ones((16, 128), jnp.float32), jnp.eye(128, dtype=jnp.float32)
    variants = [
        ("rolling_step", lambda: step(policy.params), step_leaves, kernels_of(policy.rolling_step, *step_args())),
        (
            "rolling_step_step_params", lambda: step(step_params), len(jax.tree.leaves(step_args(step_params))),
            kernels_of(policy.rolling_step, *step_args(step_params)),
        ),
        ("step_args_noop", lambda: noop(*step_args()), step_leaves, kernels_of(noop, *step_args())),
        ("one_arg_noop", lambda: one_arg(x), 1, kernels_of(one_arg, x)),
    ]
    for n in map(int, filter(None, args.chains.split(","))):
        chain = matmul_chain(n)
        variants.append((f"chain_{n}", lambda chain=chain: chain(x, w), 2, kernels_of(chain, x, w)))

    rows = []
    for name, call, leaves, kernels in variants:
        dispatch, wall = (statistics.median(v) for v in timed(call, args.repeats))
        rows.append([name, leaves, kernels, f"{dispatch:.3f}", f"{wall:.3f}", f"{dispatch / wall:.2f}"])
        print(f"{name}: dispatch {dispatch:.3f} ms, wall {wall:.3f} ms", flush=True)
    cpus = os.sched_getaffinity(0)
    blocked = jax.block_until_ready
    hosts = [
        ("as started", False, False, blocked), ("collector stopped", True, False, blocked),
        ("collector stopped, pinned to one CPU", True, True, blocked),
        ("as started, is_ready() polled", False, False, poll_until_ready),
        ("as started, spin_until_ready (polled, the GIL yielded)", False, False, spin_until_ready),
    ]
    # The hosts in turns, a share of the calls each per round, so that drift over the run
    # (the card's clocks, the host's) falls on every host alike.
    measured = {host: ([], []) for host, *_ in hosts}
    for _ in range(args.tail_rounds):
        for host, stop_collector, pin, wait in hosts:
            if stop_collector:
                gc.collect()
                gc.disable()
            if pin:  # this thread only (jax's own threads keep theirs)
                os.sched_setaffinity(0, {min(cpus)})
            try:
                dispatches, walls = timed(lambda: step(step_params), args.tail_repeats // args.tail_rounds, wait)
            finally:
                gc.enable()
                os.sched_setaffinity(0, cpus)
            measured[host][0].extend(dispatches)
            measured[host][1].extend(walls)
    tail_rows = [[host, *tails(dispatches), *tails(walls)] for host, (dispatches, walls) in measured.items()]
    publish(
        f"Host dispatch against argument leaves and kernels, {size_label(args.small)} "
        f"(serving layout, {args.attention} attention)",
        f"{provenance()}; median of {args.repeats} calls after 10 of warm-up, each call's outputs freed "
        "before the next; dispatch: the call's return; wall: its result ready. Kernels: launches per "
        "call in the compiled HLO (count_kernels.py's count).",
        [
            markdown_table(
                ["variant", "argument leaves:", "kernels:", "dispatch ms:", "wall ms:", "dispatch / wall:"], rows
            ),
            f"\nThe step's tails over {args.tail_repeats} calls a host, in turns over {args.tail_rounds} rounds, ms:\n\n"
            + markdown_table(
                ["host"] + [f"{what} {q}:" for what in ("dispatch", "wall") for q in ("P50", "P95", "P99", "max")],
                tail_rows,
            ),
        ],
        args.results,
    )


if __name__ == "__main__":
    main()
