"""Where a rolling step's time goes: a JAX profiler trace of N calls, summarised from its GPU events.

Runs `rolling_step` (or, with --function encode_context, the VLM prefill) at pi0.5 size as
benchmarks/bench_rolling.py builds it, under `jax.profiler.trace`, reads the Perfetto JSON it
writes, and prints per call: wall time, GPU busy time (the union of kernel intervals), the host's
dispatch time, the number of kernels, and the kernels that take the most time. Busy time well
below wall time means launch gaps (host-bound); many kernels with small durations mean
launch-latency-bound; a few long GEMMs mean bandwidth-bound.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import statistics
import tempfile
import time

import jax
import jax.numpy as jnp
from bench_rolling import (
    add_layer_tilings_argument, apply_layer_tilings, benchmark_model_config, random_observation, random_params,
    size_label,
)
from flax import nnx
from report import markdown_table, provenance, publish

from ravel_jax.models.serving import ATTENTION_IMPLEMENTATIONS
from ravel_jax.rolling import RollingConfig, RollingPolicy, temporal_offset


def gpu_kernel_events(trace_dir: str) -> list[dict]:
    """Complete events on GPU stream threads of the Perfetto trace under `trace_dir`."""
    (path,) = glob.glob(f"{trace_dir}/**/perfetto_trace.json.gz", recursive=True)
    with gzip.open(path) as f:
        trace = json.load(f)
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    gpu_pids = {
        e["pid"]
        for e in events
        if e.get("ph") == "M" and e.get("name") == "process_name" and "GPU" in e["args"]["name"]
    }
    stream_tids = {
        (e["pid"], e["tid"])
        for e in events
        if e.get("ph") == "M"
        and e.get("name") == "thread_name"
        and e["pid"] in gpu_pids
        and "Stream" in e["args"]["name"]
    }
    return [e for e in events if e.get("ph") == "X" and (e["pid"], e["tid"]) in stream_tids]


def busy_time_us(events: list[dict]) -> float:
    """Length of the union of [ts, ts + dur) over the events, microseconds."""
    total, end = 0.0, float("-inf")
    for start, stop in sorted((e["ts"], e["ts"] + e["dur"]) for e in events):
        if start > end:
            total += stop - start
            end = stop
        elif stop > end:
            total += stop - end
            end = stop
    return total


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--top", type=int, default=12)
    parser.add_argument("--layout", choices=["serving", "stacked"], default="stacked")
    parser.add_argument("--function", choices=["rolling_step", "encode_context"], default="rolling_step")
    parser.add_argument("--attention", choices=ATTENTION_IMPLEMENTATIONS, default="xla")
    add_layer_tilings_argument(parser)
    parser.add_argument("--hlo", help="file to write the compiled function's optimised HLO to")
    parser.add_argument("--small", action="store_true", help="fixture-size model (CPU smoke run)")
    parser.add_argument("--results", help="Markdown file to append the tables to")
    args = parser.parse_args(argv)
    tilings_label = apply_layer_tilings(args.layer_tilings)

    config = benchmark_model_config(horizon=10, text_tokens=200, small=args.small)
    graphdef, params = random_params(config, seed=0)
    policy = RollingPolicy(nnx.merge(graphdef, params), RollingConfig(10, 1), args.layout, args.attention)
    obs = random_observation(config, 1)
    context = jax.block_until_ready(policy.encode_context(policy.params, obs))
    delta = temporal_offset(jnp.array([3]), 10)
    state = policy.init_state(jax.random.key(0), 1)
    carry = {"state": state}

    if args.function == "rolling_step":
        fn, fn_args = policy.rolling_step, lambda: (policy.params, carry["state"], context, delta, obs.state)

        def call():
            actions, carry["state"] = fn(*fn_args())
            return actions
    else:
        fn, fn_args = policy.encode_context, lambda: (policy.params, obs)

        def call():
            return fn(*fn_args())

    for _ in range(10):
        jax.block_until_ready(call())
    if args.hlo:
        with open(args.hlo, "w") as f:
            f.write(fn.lower(*fn_args()).compile().as_text())

    trace_dir = tempfile.mkdtemp()
    walls, dispatches = [], []
    with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
        for _ in range(args.steps):
            start = time.perf_counter()
            out = call()
            dispatches.append((time.perf_counter() - start) * 1e3)
            jax.block_until_ready(out)
            walls.append((time.perf_counter() - start) * 1e3)
    events = gpu_kernel_events(trace_dir)
    by_name = collections.defaultdict(lambda: [0, 0.0])
    for e in events:
        by_name[e["name"]][0] += 1
        by_name[e["name"]][1] += e["dur"]
    steps = args.steps
    top = sorted(by_name.items(), key=lambda kv: -kv[1][1])[: args.top]
    publish(
        f"{args.function} profile, {size_label(args.small)} ({args.layout} layout, {args.attention} attention"
        + (f", {tilings_label})" if tilings_label else ")"),
        f"{provenance()}; {steps} calls under jax.profiler.trace.",
        [
            markdown_table(
                ["per call", "value:"],
                [
                    ["wall ms (median)", f"{statistics.median(walls):.3f}"],
                    ["host dispatch ms (median; the call's return, before the result)", f"{statistics.median(dispatches):.3f}"],
                    ["GPU busy ms", f"{busy_time_us(events) / steps / 1e3:.3f}"],
                    ["kernels", f"{len(events) / steps:.0f}"],
                    ["mean kernel us", f"{sum(e['dur'] for e in events) / max(len(events), 1):.2f}"],
                ],
            ),
            markdown_table(
                ["kernel", "per call:", "us per call:"],
                [[name[:80], f"{count / steps:.1f}", f"{dur / steps:.1f}"] for name, (count, dur) in top],
            ),
        ],
        args.results,
    )

if __name__ == "__main__":
    main()
