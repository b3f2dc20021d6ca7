"""The asynchronous runtime at pi0.5 size: threads against interleaved, side by side, at 100 Hz.

Random bf16 weights at openpi's real sizes (gemma_2b + gemma_300m expert + SigLIP So400m/14,
offset conditioning), 3 cameras, 200 text tokens, K = 10 slots of h = 1, batch 1, on the host's
monotonic clock. A simulated camera delivers a new observation (cycling through a few random
ones already on the device) at --camera-hz, stamped when it is handed to the loop; the action
loop runs --ticks ticks at --control-hz (`ravel_jax.runtime.run_fixed_rate`).

Designs (DESIGN.md section 4): "threads P" (a context worker thread encodes the newest
observation while the loop steps, in one call for P = 1 or piece by piece, waiting for each, so
that a rolling step queues behind one piece at most) and "interleaved P" (the prefill in P
pieces, one per tick, dispatched after the tick's rolling step; the tick of the last piece runs
it and then steps against the context it finishes, in one jitted call; a context every P
ticks). --balance measured (the
default) cuts the pieces by unit times measured on the device rather than by FLOPs; the table
names each split.

Reported per design: observation age P50 / P95 (paper appendix: dispatch time minus the source
observation's receipt time), achieved control rate, tick duration P50 / P95 / max, tick jitter
(standard deviation of the interval between dispatches, and P95 of how late ticks start after
their slot), deadline misses, skipped slots, held ticks and contexts published. Goal: 100 Hz with
age P95 <= 30 ms and no miss in 10,000 ticks. Each design first runs --warmup ticks (compiling
everything) on a throwaway loop. Prints a table and, with --results, appends it with card, date
and commit (benchmarks/report.py) to a Markdown file. Needs jax, flax and numpy only.
"""

from __future__ import annotations

import argparse

import jax
from bench_rolling import benchmark_model_config, random_observation, random_params, size_label
from flax import nnx
from report import markdown_table, provenance, publish

from ravel_jax.rolling import RollingConfig
from ravel_jax.runtime import ActionLoop, MonotonicClock, RuntimeConfig, RuntimeKernels, run_fixed_rate


def describe_piece(piece) -> str:
    """"3c+8L": a piece of three SigLIP passes and eight Gemma layers."""
    parts = [f"{len(piece.cameras)}c"] if piece.cameras else []
    if piece.layers is not None:
        parts.append(f"{piece.layers[1] - piece.layers[0]}L")
    return "+".join(parts)


def run_design(kernels, config: RuntimeConfig, frames, ticks: int, camera_hz: float):
    """One loop over `ticks` ticks; returns (timing summary, skipped slots, contexts published)."""
    clock = MonotonicClock()
    loop = ActionLoop(kernels, config, clock=clock)
    loop.observe(frames[0])
    loop.start()
    camera = {"next": clock.now(), "count": 1}
    published = {"seq": -1, "count": 0}

    def before_tick(k, slot):
        if slot >= camera["next"]:
            loop.observe(frames[camera["count"] % len(frames)])
            camera["count"] += 1
            camera["next"] += 1.0 / camera_hz
        latest = loop.contexts.latest()
        if latest.obs_seq != published["seq"]:
            published["seq"] = latest.obs_seq
            published["count"] += 1

    try:
        run = run_fixed_rate(loop, ticks, before_tick)
    finally:
        loop.close()
    return loop.timing.summary(), run.skipped, published["count"]


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=10_000)
    parser.add_argument("--warmup", type=int, default=300)
    parser.add_argument("--control-hz", type=float, default=100.0)
    parser.add_argument("--camera-hz", type=float, default=100.0)
    parser.add_argument("--pieces", type=int, nargs="+", default=[1, 2, 3], help="interleaved splits")
    parser.add_argument(
        "--threads-pieces", type=int, nargs="+", default=[1, 3],
        help="threads designs: the worker's prefill split (1: one call)",
    )
    parser.add_argument("--text-tokens", type=int, default=200)
    parser.add_argument("--frames", type=int, default=4, help="distinct observations cycled")
    parser.add_argument("--max-offset", type=int, default=1000, help="hold past this many steps")
    parser.add_argument("--layout", choices=["serving", "stacked"], default="serving")
    parser.add_argument("--attention", choices=["xla", "cudnn"], default="xla")
    parser.add_argument(
        "--balance", choices=["flops", "measured"], default="measured",
        help="how the prefill is cut into pieces (measured: unit times on this device)",
    )
    parser.add_argument(
        "--modulation", choices=["dense", "table"], default="dense",
        help="adaRMS modulations from their weights or from a precomputed table",
    )
    parser.add_argument("--results", help="Markdown file to append the table to")
    parser.add_argument("--small", action="store_true", help="fixture-size model (CPU smoke run)")
    args = parser.parse_args(argv)

    rolling_config = RollingConfig(10, 1)
    model_config = benchmark_model_config(rolling_config.horizon, args.text_tokens, args.small)
    graphdef, params = random_params(model_config, seed=0)
    model = nnx.merge(graphdef, params)
    frames = [random_observation(model_config, seed) for seed in range(args.frames)]
    # Interleaved first: on a short device lease, its 10,000 ticks are the ones to have.
    designs = [("interleaved", p) for p in args.pieces] + [("threads", p) for p in args.threads_pieces]
    rows = []
    for design, pieces in designs:
        kernels = RuntimeKernels(
            model, rolling_config, pieces, args.layout, args.attention, args.balance,
            args.modulation,
        )
        config = RuntimeConfig(control_hz=args.control_hz, max_offset=args.max_offset, design=design)
        run_design(kernels, config, frames, args.warmup, args.camera_hz)
        summary, skipped, contexts = run_design(kernels, config, frames, args.ticks, args.camera_hz)
        name = f"{design} {len(kernels.pieces)}"
        split = " / ".join(describe_piece(piece) for piece in kernels.pieces)
        rows.append((name, split, summary, skipped, contexts))
        costs = kernels.unit_costs and tuple(f"{c * 1e3:.3f} ms" for c in kernels.unit_costs)
        print(f"{name} [{split}; unit costs {costs}]: {summary}, skipped {skipped}, contexts {contexts}", flush=True)

    publish(
        f"Async runtime, threads vs interleaved, {size_label(args.small)}, {args.layout} layout, "
        f"{args.attention} attention, {args.modulation} modulation, pieces cut by {args.balance} cost",
        f"{provenance()}; {args.ticks} ticks at {args.control_hz:g} Hz, camera {args.camera_hz:g} Hz, "
        f"batch 1, 3 cameras, {model_config.max_token_len} text tokens, K={rolling_config.num_slots}, "
        f"h={rolling_config.actions_per_slot}. Age: dispatch minus source-observation receipt. "
        "Jitter: std of dispatch intervals; late: P95 of tick start after its slot. Goal: age P95 "
        "<= 30 ms, 0 misses.",
        markdown_table(
            [
                "design", "pieces (c: cameras, L: layers)", "rate Hz:", "age P50 ms:", "age P95 ms:",
                "tick P50 ms:", "tick P95 ms:", "tick max ms:", "jitter ms:", "late P95 ms:",
                "misses:", "skipped:", "held:", "contexts:",
            ],
            [
                [
                    name, split, f"{s['rate_hz']:.2f}", f"{s['age_p50']:.2f}", f"{s['age_p95']:.2f}",
                    f"{s['tick_p50']:.3f}", f"{s['tick_p95']:.3f}", f"{s['tick_max']:.3f}",
                    f"{s['interval_std']:.3f}", f"{s['start_late_p95']:.3f}", s["misses"], skipped,
                    s["held"], contexts,
                ]
                for name, split, s, skipped, contexts in rows
            ],
        ),
        args.results,
    )

if __name__ == "__main__":
    main()
