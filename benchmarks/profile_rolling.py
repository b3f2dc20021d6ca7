"""Where a rolling step's time goes: a JAX profiler trace of N calls, summarised from its GPU events.

Runs `rolling_step` (or, with --function encode_context, the VLM prefill) at pi0.5 size as
benchmarks/bench_rolling.py builds it, under `jax.profiler.trace`, reads the Perfetto JSON it
writes, and prints per call: wall time and the host's dispatch time (with the profiler and
without it, which slows the host), GPU busy time (the union of kernel intervals) and span, the
number of kernels, the kernels that take the most time, the GPU's idle gaps by the kernel they
precede, and the host's events that take the most time. Busy time well below wall time means
launch gaps: the host events say where the host's share goes, the idle gaps within the span
which kernel boundaries cost the GPU, and (on a GPU) the time from each call's start to its
first kernel and from its last kernel to its result, where the wall exceeds the span. Many
kernels with small durations mean launch-latency-bound; a few long GEMMs mean bandwidth-bound.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import statistics
import tempfile

import jax
import jax.numpy as jnp
from bench_rolling import (
    WAITS, add_kernel_arguments, add_prefill_arguments, add_wait_argument, apply_kernel_arguments, benchmark_policy,
    dispatch_and_wall, setup_label, size_label,
)
from report import markdown_table, provenance, publish

from ravel_jax.models.serving import ATTENTION_IMPLEMENTATIONS
from ravel_jax.rolling import temporal_offset


def trace_events(trace_dir: str) -> list[dict]:
    """Every event of the Perfetto JSON trace under `trace_dir`."""
    (path,) = glob.glob(f"{trace_dir}/**/perfetto_trace.json.gz", recursive=True)
    with gzip.open(path) as f:
        trace = json.load(f)
    return trace["traceEvents"] if isinstance(trace, dict) else trace


def _gpu_pids(events: list[dict]) -> set:
    return {
        e["pid"]
        for e in events
        if e.get("ph") == "M" and e.get("name") == "process_name" and "GPU" in e["args"]["name"]
    }


def kernel_events(events: list[dict]) -> list[dict]:
    """The complete events on GPU stream threads among a trace's `events`."""
    gpu_pids = _gpu_pids(events)
    stream_tids = {
        (e["pid"], e["tid"])
        for e in events
        if e.get("ph") == "M"
        and e.get("name") == "thread_name"
        and e["pid"] in gpu_pids
        and "Stream" in e["args"]["name"]
    }
    return [e for e in events if e.get("ph") == "X" and (e["pid"], e["tid"]) in stream_tids]


def gpu_kernel_events(trace_dir: str) -> list[dict]:
    """Complete events on GPU stream threads of the Perfetto trace under `trace_dir`."""
    return kernel_events(trace_events(trace_dir))


def host_events(events: list[dict]) -> list[dict]:
    """The complete events of the host's threads among a trace's `events` (the runtime's own,
    such as PjitFunction or ExecutePrepare; not the Python tracer's frames, whose names start
    with '$')."""
    gpu_pids = _gpu_pids(events)
    return [e for e in events if e.get("ph") == "X" and e["pid"] not in gpu_pids and not e["name"].startswith("$")]


def per_name(events: list[dict]) -> list[tuple[str, int, float]]:
    """(name, count, total us) over `events`, the longest first."""
    totals = collections.defaultdict(lambda: [0, 0.0])
    for e in events:
        totals[e["name"]][0] += 1
        totals[e["name"]][1] += e["dur"]
    return sorted(((name, count, dur) for name, (count, dur) in totals.items()), key=lambda row: -row[2])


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


def call_runs(events: list[dict], calls: int) -> list[list[dict]]:
    """`events` in time order, cut into `calls` runs of equal length: one run a profiled call,
    each call launching the same kernels (a gap between kernels does not tell calls apart; a
    host may leave the GPU idle for tens of us inside one call)."""
    ordered = sorted(events, key=lambda e: e["ts"])
    per_call = len(ordered) // calls if calls and len(ordered) % calls == 0 else 0
    if not per_call:
        raise ValueError(f"{len(ordered)} kernel events do not split into {calls} calls of equal length")
    return [ordered[c * per_call : (c + 1) * per_call] for c in range(calls)]


def run_span_us(run: list[dict]) -> float:
    """A run's first kernel's start to its last kernel's end, us."""
    return max(e["ts"] + e["dur"] for e in run) - run[0]["ts"]


def kernel_gaps(events: list[dict], calls: int) -> tuple[float, list[tuple[str, int, float]]]:
    """(the GPU's span per call in us, first kernel's start to last kernel's end; the idle
    gaps before each kernel within a call as `per_name` rows, each gap under the name of the
    kernel it came before). The events are cut into calls by `call_runs`."""
    runs = call_runs(events, calls)
    gaps = []
    for run in runs:
        end = run[0]["ts"] + run[0]["dur"]
        for e in run[1:]:
            gaps.append({"name": e["name"], "dur": max(e["ts"] - end, 0.0)})
            end = max(end, e["ts"] + e["dur"])
    return sum(run_span_us(run) for run in runs) / calls, per_name(gaps)


CALL_ANNOTATION = "profiled call"  # the host's span of each timed call's dispatch in the trace


def call_latencies(kernels: list[dict], calls: list[dict], walls_ms: list[float]) -> tuple[float, float]:
    """Medians over the calls, in us, of the time from each call's start (`calls`: its
    CALL_ANNOTATION events) to its first kernel's start, and from its last kernel's end to its
    result being ready (`walls_ms`: each call's wall time). The kernels are cut into one run
    per call as `kernel_gaps` cuts them."""
    ordered = sorted(kernels, key=lambda e: e["ts"])
    starts = sorted(e["ts"] for e in calls)
    if len(starts) != len(walls_ms) or not starts or len(ordered) % len(starts):
        raise ValueError(
            f"{len(ordered)} kernel events, {len(starts)} calls and {len(walls_ms)} wall times do not match"
        )
    per_call = len(ordered) // len(starts)
    to_first, after_last = [], []
    for i, (start, wall) in enumerate(zip(starts, walls_ms, strict=True)):
        run = ordered[i * per_call : (i + 1) * per_call]
        to_first.append(run[0]["ts"] - start)
        after_last.append(start + wall * 1e3 - max(e["ts"] + e["dur"] for e in run))
    return statistics.median(to_first), statistics.median(after_last)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--top", type=int, default=12)
    parser.add_argument("--layout", choices=["serving", "stacked"], default="stacked")
    parser.add_argument("--function", choices=["rolling_step", "encode_context"], default="rolling_step")
    parser.add_argument("--attention", choices=ATTENTION_IMPLEMENTATIONS, default="xla")
    add_prefill_arguments(parser)
    add_kernel_arguments(parser)
    parser.add_argument(
        "--drop-outputs", action="store_true",
        help="free each call's outputs before the next call (as a control loop that has copied its "
        "actions out), instead of holding them through it",
    )
    add_wait_argument(parser)
    parser.add_argument("--hlo", help="file to write the compiled function's optimised HLO to")
    parser.add_argument("--small", action="store_true", help="fixture-size model (CPU smoke run)")
    parser.add_argument("--results", help="Markdown file to append the tables to")
    args = parser.parse_args(argv)
    kernels_label = apply_kernel_arguments(args)

    policy, obs = benchmark_policy(args.layout, args.attention, args.small, args.prefill_gemms, args.prefill_attention)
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

    def annotated_call():
        with jax.profiler.TraceAnnotation(CALL_ANNOTATION):
            return call()

    def timed_calls() -> tuple[float, float, object, list[float]]:
        """Medians (ms) of the wall time and the host dispatch of `args.steps` calls, the last
        call's result, and every call's wall time."""
        dispatches, walls, out = dispatch_and_wall(
            annotated_call, args.steps, drop_outputs=args.drop_outputs, wait=WAITS[args.wait]
        )
        return statistics.median(walls), statistics.median(dispatches), out, walls

    bare_wall, bare_dispatch, _, _ = timed_calls()
    trace_dir = tempfile.mkdtemp()
    with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
        wall, dispatch, out, walls = timed_calls()
    # The same calls from the same seeds give the same result under any flags that leave the
    # computation as it is (the kernels add in a fixed order): a check on flag variants.
    checksum = sum(float(jnp.sum(jnp.abs(leaf.astype(jnp.float32)))) for leaf in jax.tree.leaves(out))
    trace = trace_events(trace_dir)
    events = kernel_events(trace)
    steps = args.steps
    # The prefill's GEMMs and attention are named where the flags chose other than the defaults.
    prefill = ", ".join(filter(None, [
        f"{policy.prefill_gemms} prefill GEMMs" if args.prefill_gemms else "",
        f"{policy.prefill_attention} prefill attention" if args.prefill_attention != "xla" else "",
    ]))
    top = per_name(events)[: args.top]
    host_top = per_name(host_events(trace))[: args.top]
    span, gaps = kernel_gaps(events, steps) if events else (0.0, [])
    # Where the wall exceeds the GPU's span: before its first kernel, and after its last.
    latencies = []
    if events:
        calls = [e for e in host_events(trace) if e["name"] == CALL_ANNOTATION]
        to_first, after_last = call_latencies(events, calls, walls)
        latencies = [
            ["the call's start to its first kernel's, ms (median)", f"{to_first / 1e3:.3f}"],
            ["its last kernel's end to its result being ready, ms (median)", f"{after_last / 1e3:.3f}"],
        ]
    publish(
        f"{args.function} profile, {size_label(args.small)} "
        + setup_label(args.layout, args.attention, ", ".join(filter(None, [prefill, kernels_label]))),
        f"{provenance()}; {steps} calls under jax.profiler.trace"
        + ("; each call's outputs freed before the next" if args.drop_outputs else "; each call's outputs held through the next")
        + ("; each result polled ready (spin_until_ready)." if args.wait == "poll" else "; each result waited for by block_until_ready."),
        [
            markdown_table(
                ["per call", "value:"],
                [
                    ["wall ms (median)", f"{wall:.3f}"],
                    ["host dispatch ms (median; the call's return, before the result)", f"{dispatch:.3f}"],
                    ["wall ms without the profiler (median)", f"{bare_wall:.3f}"],
                    ["host dispatch ms without the profiler (median)", f"{bare_dispatch:.3f}"],
                    ["sum of the last call's absolute outputs", f"{checksum:.6e}"],
                    ["GPU busy ms", f"{busy_time_us(events) / steps / 1e3:.3f}"],
                    ["GPU span ms (first kernel's start to last kernel's end)", f"{span / 1e3:.3f}"],
                    ["GPU idle ms within the span", f"{sum(dur for _, _, dur in gaps) / steps / 1e3:.3f}"],
                    *latencies,
                    ["kernels", f"{len(events) / steps:.0f}"],
                    ["mean kernel us", f"{sum(e['dur'] for e in events) / max(len(events), 1):.2f}"],
                ],
            ),
            *(
                markdown_table(
                    [what, "per call:", "us per call:"],
                    [[name[:80], f"{count / steps:.1f}", f"{dur / steps:.1f}"] for name, count, dur in rows],
                )
                for what, rows in [
                    ("kernel", top),
                    ("GPU idle before kernel", gaps[: args.top]),
                    ("host event (nested events each count in full)", host_top),
                ]
            ),
        ],
        args.results,
    )

if __name__ == "__main__":
    main()
