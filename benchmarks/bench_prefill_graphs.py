"""The VLM prefill (`encode_context`) under XLA option variants, with each call's outputs freed
before the next, held through it, and held with every call's observation in new buffers.

A caller that keeps a context while the next one is encoded (the runtime's context worker
does: the action loop reads the old context until the new one is ready) makes every call's
outputs land where the last call's did not, and each new camera frame arrives in buffers of
its own. XLA runs the prefill as CUDA graphs and records a graph again whenever a buffer it
uses has moved (`command_buffer::update`), so the held cases pay that on the host every call
while the GPU waits. This benchmark times the three cases for each variant: a variant is
`label=OPTION=VALUE[;OPTION=VALUE...]`, XLA options added to the policy's own prefill options
(`rolling.PREFILL_COMPILER_OPTIONS`), e.g. `no_graphs=xla_gpu_enable_command_buffer=` (no
CUDA graphs: every kernel launched on its own) or
`skip=xla_gpu_command_buffer_update_mode=SKIP_PROFILED`. With --encoder, one more row per case:
`ravel_jax.runtime.ContextEncoder` over the policy's own prefill, which encodes into buffers of
its own and hands out a copy (its working buffers must stay put through every call after the
first; the benchmark checks). With --stages, one more: the policy's own `encode_context`, two
executables (SigLIP's, then the LLM's; `ravel_jax.rolling.TwoStagePrefill`), where every variant
runs the prefill as one. The first variant is the baseline of the ratio column; the variants run in turns, `--rounds` times, in one process, on the same
parameters and observation (copied to 4 sets of buffers for the new-observation case, before
the timing); their outputs must agree.

  python benchmarks/bench_prefill_graphs.py --variant graphs= \
      --variant no_graphs=xla_gpu_enable_command_buffer= --results benchmarks/RESULTS.md
"""

from __future__ import annotations

import argparse
import statistics

import jax
import numpy as np
from bench_rolling import benchmark_policy, dispatch_and_wall, size_label
from report import markdown_table, provenance, publish

from ravel_jax.models.serving import ATTENTION_IMPLEMENTATIONS
from ravel_jax.rolling import PREFILL_COMPILER_OPTIONS
from ravel_jax.runtime import ContextEncoder


def parse_variant(text: str) -> tuple[str, dict[str, str]]:
    """'no_graphs=xla_gpu_enable_command_buffer=' -> ("no_graphs", {"xla_gpu_enable_command_buffer": ""})."""
    label, sep, rest = text.partition("=")
    if not sep or not label:
        raise SystemExit(f"--variant {text!r}: expected label=[OPTION=VALUE[;OPTION=VALUE...]]")
    options = {}
    for item in filter(None, rest.split(";")):
        option, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--variant {text!r}: {item!r} is not OPTION=VALUE")
        options[option] = value
    return label, options


def checksum(context) -> float:
    return sum(float(np.abs(np.asarray(leaf, np.float32)).sum()) for leaf in jax.tree.leaves(context))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variant", action="append", required=True, help="label=[OPTION=VALUE[;...]]")
    parser.add_argument(
        "--encoder", action="store_true", help="also time ravel_jax.runtime.ContextEncoder (the runtime's encoder)"
    )
    parser.add_argument(
        "--stages", action="store_true",
        help="also time the policy's own encode_context: two executables, SigLIP's and then the LLM's "
        "(rolling.TwoStagePrefill), where every variant is the prefill as one",
    )
    parser.add_argument("--calls", type=int, default=30, help="timed calls per variant, case and round")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--layout", choices=["serving", "stacked"], default="serving")
    parser.add_argument("--attention", choices=ATTENTION_IMPLEMENTATIONS, default="pallas_layers")
    parser.add_argument("--small", action="store_true", help="fixture-size model (CPU smoke run)")
    parser.add_argument("--results", help="Markdown file to append the table to")
    args = parser.parse_args(argv)
    variants = [parse_variant(v) for v in args.variant]

    policy, obs = benchmark_policy(args.layout, args.attention, args.small)
    # The same observation in 4 sets of buffers of their own, as new camera frames arrive.
    frames = [jax.tree.map(lambda x: x.copy(), obs) for _ in range(4)]
    base_options = PREFILL_COMPILER_OPTIONS[policy.prefill_gemms] or {}

    def prefill(params, obs):
        return policy.merge(params).prefill(obs)

    cases = {"freed": (True, False), "held": (False, False), "held, new observation": (False, True)}
    calls, sums, paths = {}, {}, {}

    def add(label: str, encode) -> None:
        """Times `encode(observation)` as `label`: its calls on obs and on the new frames, warmed
        up, and its output sum."""
        calls[label, False] = lambda: encode(obs)
        count = iter(range(1 << 62))
        calls[label, True] = lambda: encode(frames[next(count) % len(frames)])
        for _ in range(3):
            out = jax.block_until_ready(calls[label, False]())
        sums[label] = checksum(out)
        print(f"{label}: compiled, output sum {sums[label]:.6e}", flush=True)

    for label, options in variants:
        jitted = jax.jit(prefill, compiler_options={**base_options, **options} or None)
        add(label, lambda o, jitted=jitted: jitted(policy.params, o))
    others = []
    if args.stages:
        others.append(("two_stages", "RollingPolicy.encode_context: SigLIP, then the LLM",
                       lambda o: policy.encode_context(policy.params, o)))
    if args.encoder:
        encoder = ContextEncoder(policy, policy.params)
        others.append(("encoder", "ContextEncoder", encoder))
    for label, path, encode in others:
        add(label, encode)
        variants.append((label, {}))
        paths[label] = path
    if args.encoder:
        working = encoder.working_buffers()
    base_label = variants[0][0]
    for label, total in sums.items():
        if total != sums[base_label]:
            print(f"note: {label}'s outputs sum to {total:.6e} against {sums[base_label]:.6e}", flush=True)

    walls = {(label, case): [] for label, _ in variants for case in cases}
    dispatches = {key: [] for key in walls}
    for _ in range(args.rounds):
        for label, _ in variants:
            for case, (drop, new_frames) in cases.items():
                dispatch, wall, out = dispatch_and_wall(calls[label, new_frames], args.calls, drop_outputs=drop)
                del out
                dispatches[label, case] += dispatch
                walls[label, case] += wall
    if args.encoder and encoder.working_buffers() != working:
        raise SystemExit("encoder: its working buffers moved between calls")
    rows = []
    for case in cases:
        base = statistics.median(walls[base_label, case])
        for label, options in variants:
            wall, dispatch = walls[label, case], dispatches[label, case]
            median = statistics.median(wall)
            rows.append([
                label, paths.get(label) or "; ".join(f"{k}={v}" for k, v in options.items()),
                case,
                f"{median:.3f}", f"{np.percentile(wall, 95):.3f}", f"{statistics.median(dispatch):.3f}",
                f"{median / base:.3f}", f"{sums[label]:.6e}",
            ])
        print(f"{case}: " + ", ".join(f"{r[0]} {r[3]} ms" for r in rows[-len(variants):]), flush=True)
    publish(
        f"encode_context under XLA option variants, outputs freed or held, {size_label(args.small)} "
        f"({args.layout} layout, {args.attention} attention, {policy.prefill_gemms} prefill GEMMs)",
        f"{provenance()}; batch 1, 3 cameras, 200 text tokens; {args.rounds} rounds of {args.calls} calls per "
        "variant and case, the variants in turns in one process. Freed: each call's outputs deleted before the "
        "next call; held: kept through it (as a caller that keeps the last context); new observation: held, "
        "and each call's observation one of 4 copies in buffers of their own. Ratio: median over the "
        f"first variant's ({base_label}) in the same case.",
        markdown_table(
            ["variant", "XLA options added (or path)", "outputs", "median ms:", "P95 ms:", "dispatch ms:", f"ratio to {base_label}:",
             "output sum:"],
            rows,
        ),
        args.results,
    )


if __name__ == "__main__":
    main()
