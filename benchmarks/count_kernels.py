"""Kernel launches per call of the rolling-inference functions on an H100, counted without a GPU.

Compiles the functions of benchmarks/bench_rolling.py at pi0.5 size (bf16, 3 cameras, 200 text
tokens, K = 10, h = 1, batch 1) for a compile-only H100 (JAX's deviceless compilation: the CUDA
plugin and the card's description in h100_sxm.txtpb beside this file) and reads the optimised
HLO. Every fusion, custom call (cuBLAS, cuDNN, Triton) and copy of the entry computation is one
kernel launch; a while loop counts its body and condition once per iteration of its known trip
count. At batch 1 the rolling step is launch-bound (H200 profile in RESULTS.md: 319 kernels,
0.90 ms busy, 1.38 ms wall), so the count is the number to drive down between GPU runs.

No autotuning runs without the card, so tile sizes and split-K factors may differ from a GPU
compile; the serving-layout rolling step's count (319 at d356380) equals what the profiler saw
on an H200 at that commit.

  python benchmarks/count_kernels.py --layout serving --functions rolling_step,encode_context

Needs the CUDA plugin of the pinned jax (`pip install "jax[cuda12]==0.11.2"`), not a GPU; run
it with JAX_PLATFORMS=cpu so that jax does not look for a card.
"""

from __future__ import annotations

import argparse
import collections
import os
import re
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
from bench_rolling import (
    add_kernel_arguments, add_prefill_arguments, apply_kernel_arguments, benchmark_model_config, random_observation,
    setup_label,
)
from flax import nnx
from report import markdown_table, provenance, publish

from ravel_jax.models.geglu_gemm import tiling_for
from ravel_jax.models.serving import ATTENTION_IMPLEMENTATIONS, to_serving_layout, use_geglu_kernel
from ravel_jax.rolling import RollingConfig, RollingPolicy, default_prefill_gemms

HERE = Path(__file__).resolve().parent
FUNCTIONS = (
    "rolling_step", "rolling_step_table", "encode_context", "synchronous_chunk", "full_denoise_chunk"
)
# Opcodes that launch nothing: views, tuples and values the runtime hands over.
FREE_OPCODES = {"parameter", "constant", "bitcast", "get-tuple-element", "tuple", "after-all", "opt-barrier"}


def compile_only_device(target: Path):
    """A compile-only CUDA device described by the GpuTargetConfigProto text in `target`."""
    from jax.experimental import topologies

    try:
        topology = topologies.get_topology_desc(
            target.stem, platform="cuda", target_config=target.read_text(), topology="1x1x1"
        )
    except Exception as e:  # the plugin's absence shows up as several error types
        raise SystemExit(
            f"count_kernels: no compile-only CUDA device ({type(e).__name__}: {e}). It needs the "
            f'CUDA plugin of jax {jax.__version__}: pip install "jax[cuda12]=={jax.__version__}" '
            "(no GPU needed)"
        ) from e
    return topology.devices[0]


def answer_cudnn_checks_for_hopper() -> None:
    """jax's cuDNN attention asks the local device for its compute capability before it lowers;
    a compile-only device is not local, so answer for the target (9.0, an H100)."""
    from jax._src.cudnn import fused_attention_stablehlo as cudnn_attention

    cudnn_attention.check_compute_capability = lambda capability: float(capability) <= 9.0
    cudnn_attention.is_cuda_compute_capability_equal = lambda capability: capability == "9.0"


def abstract_on(device, tree, dtype=None):
    """`tree` (arrays or ShapeDtypeStructs) as ShapeDtypeStructs placed on `device`; float leaves
    cast to `dtype` when given."""
    sharding = jax.sharding.SingleDeviceSharding(device)

    def one(x):
        leaf_dtype = dtype if dtype is not None and jnp.issubdtype(x.dtype, jnp.floating) else x.dtype
        return jax.ShapeDtypeStruct(x.shape, leaf_dtype, sharding=sharding)

    return jax.tree.map(one, tree)


def calls_of(
    device, layout: str, attention: str, prefill_gemms: str | None = None, prefill_attention: str = "xla"
) -> dict:
    """{function: [(jitted, abstract args), ...]} for the functions in FUNCTIONS: the
    executables one call runs, in order (the chunks run the prefill's, then their steps')."""
    config = benchmark_model_config(horizon=10, text_tokens=200, small=False)
    prefill_gemms = prefill_gemms or default_prefill_gemms(layout, config.vlm, device)

    def build():
        model = config.create(nnx.Rngs(0))
        if layout == "stacked":
            return model
        model = to_serving_layout(model)
        return use_geglu_kernel(model, tiling_for(device)) if prefill_gemms == "cublas_geglu" else model

    # The model in its final layout, abstractly; "stacked" then leaves it as it is, and the
    # policy sets the attention (on its own copy, as it does for every layout).
    policy = RollingPolicy(
        nnx.eval_shape(build), RollingConfig(10, 1), "stacked", attention,
        prefill_gemms=prefill_gemms, prefill_attention=prefill_attention,
    )
    on = lambda tree, dtype=None: abstract_on(device, tree, dtype)  # noqa: E731
    params = on(policy.params, jnp.bfloat16)  # bench_rolling's random_params are bf16 throughout
    obs = on(jax.eval_shape(lambda: random_observation(config, 1)))
    state = on(jax.eval_shape(lambda: policy.init_state(jax.random.key(0), 1)))
    context = on(jax.eval_shape(policy.encode_context, params, obs))
    table = on(jax.eval_shape(lambda pr: policy.modulation_table(pr, 0.0, 1000), params))
    array = lambda dtype, shape=(): on(jax.ShapeDtypeStruct(shape, dtype))  # noqa: E731
    noise = array(jnp.float32, (1, config.action_horizon, config.action_dim))
    robot_state = obs.state
    encode = (policy.encode_context, (params, obs))
    return {
        "rolling_step": [(policy.rolling_step, (params, state, context, array(jnp.float32, (1,)), robot_state))],
        "rolling_step_table": [
            (policy.rolling_step_table, (params, table, state, context, array(jnp.int32, (1,)), robot_state))
        ],
        "encode_context": [encode],
        "synchronous_chunk": [
            encode, (policy.synchronous_updates, (params, state, context, robot_state, array(jnp.float32)))
        ],
        "full_denoise_chunk": [encode, (policy.denoise_chunk, (params, context, robot_state, noise))],
    }


def parse_computations(hlo: str) -> tuple[dict[str, list[tuple[str, str]]], str]:
    """({computation: [(opcode, instruction line)]}, entry name) of optimised HLO text."""
    computations, current, entry = {}, None, None
    for line in hlo.splitlines():
        header = re.match(r"^(ENTRY )?%(\S+) .*\{$", line)
        if header:
            current = header.group(2)
            computations[current] = []
            if header.group(1):
                entry = current
        elif line.startswith("}"):
            current = None
        elif current is not None and " = " in line:
            computations[current].append((opcode_of(line), line))
    if entry is None:
        raise ValueError("optimised HLO without an ENTRY computation")
    return computations, entry


def opcode_of(line: str) -> str:
    """The opcode of one HLO instruction line: the word after its (possibly tuple) shape."""
    rhs = line.split(" = ", 1)[1]
    if rhs.startswith("("):
        depth = 0
        for end, ch in enumerate(rhs):
            depth += (ch == "(") - (ch == ")")
            if depth == 0:
                break
        rest = rhs[end + 1 :].lstrip()
    else:
        rest = rhs.split(" ", 1)[1]
    return rest.split("(", 1)[0]


def kernel_kind(opcode: str, line: str) -> str:
    """A launch's category: gemm, attention, conv, triton, mosaic, fusion, copy, or the opcode
    or custom-call target itself."""
    if opcode == "custom-call":
        target = re.search(r'custom_call_target="([^"]+)"', line).group(1)
        if "cublas" in target:
            return "gemm"
        if "fmha" in target:
            return "attention"
        if "cudnn$conv" in target:  # SigLIP's patch embedding
            return "conv"
        if "triton" in target:
            return "triton"
        if "mosaic_gpu" in target:  # the prefill's GeGLU product ("cublas_geglu") and attention ("mosaic")
            return "mosaic"
        return target
    if opcode == "fusion":
        # A Triton GEMM, or a cuBLAS call that reads its weight slice in place (dynamic-slice fusion).
        gemm = re.match(r"\s+(ROOT )?%gemm_fusion", line) or "calls=%dynamic-slice-fusion" in line
        return "gemm" if gemm else "fusion"
    return opcode


def count_launches(computations, name: str) -> collections.Counter:
    """Kernel launches per category of one run of computation `name`."""
    counts = collections.Counter()
    for opcode, line in computations[name]:
        if opcode in FREE_OPCODES:
            continue
        if opcode == "while":
            trip = re.search(r'"known_trip_count":\{"n":"(\d+)"', line)
            if trip is None:
                raise ValueError(f"while loop without a known trip count: {line.strip()[:120]}")
            body = re.search(r"body=%([\w.-]+)", line).group(1)
            condition = re.search(r"condition=%([\w.-]+)", line).group(1)
            for _ in range(int(trip.group(1))):
                counts += count_launches(computations, body) + count_launches(computations, condition)
        elif opcode == "call":
            counts += count_launches(computations, re.search(r"to_apply=%([\w.-]+)", line).group(1))
        elif opcode == "conditional":
            branches = re.search(r"branch_computations=\{([^}]*)\}", line).group(1)
            counts += max(
                (count_launches(computations, b.strip().lstrip("%")) for b in branches.split(",")),
                key=lambda c: sum(c.values()),
            )
        else:
            counts[kernel_kind(opcode, line)] += 1
    return counts


def grid_dependency_instructions(ptx: str) -> dict[str, tuple[int, int]]:
    """{kernel: (griddepcontrol.wait count, griddepcontrol.launch_dependents count)} of each
    `.entry` in PTX text."""
    found, kernel = {}, None
    for line in ptx.splitlines():
        if entry := re.search(r"\.entry\s+([\w$]+)", line):
            kernel = entry.group(1)
            found[kernel] = (0, 0)
        elif kernel is not None and "griddepcontrol." in line:
            waits, releases = found[kernel]
            found[kernel] = (waits + ("griddepcontrol.wait" in line), releases + ("launch_dependents" in line))
    return found


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--layout", choices=["serving", "stacked"], default="serving")
    parser.add_argument("--attention", choices=ATTENTION_IMPLEMENTATIONS, default="xla")
    add_kernel_arguments(parser)
    parser.add_argument("--functions", default="rolling_step,rolling_step_table",
                        help=f"comma-separated, of {', '.join(FUNCTIONS)}")
    add_prefill_arguments(parser)
    parser.add_argument("--target", type=Path, default=HERE / "h100_sxm.txtpb")
    parser.add_argument("--hlo", type=Path, help="folder to write each function's optimised HLO to")
    parser.add_argument(
        "--grid-dependency", action="store_true",
        help="also read the compiled PTX: which kernels wait on the kernels before them and which "
        "let the next launch early (programmatic dependent launch)",
    )
    parser.add_argument("--results", help="Markdown file to append the table to")
    args = parser.parse_args(argv)
    kernels_label = apply_kernel_arguments(args)
    wanted = args.functions.split(",")
    if unknown := sorted(set(wanted) - set(FUNCTIONS)):
        raise SystemExit(f"--functions: unknown {unknown}; known: {', '.join(FUNCTIONS)}")

    ptx_dir = None
    if args.grid_dependency:  # before the CUDA plugin starts and reads XLA_FLAGS
        ptx_dir = Path(tempfile.mkdtemp(prefix="count_kernels_ptx_"))
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_dump_to={ptx_dir} --xla_dump_emitter_re=.*"
    device = compile_only_device(args.target)
    if args.attention == "cudnn":
        answer_cudnn_checks_for_hopper()
    calls = calls_of(device, args.layout, args.attention, args.prefill_gemms, args.prefill_attention)
    rows, dependencies, seen = {}, {}, set()
    for name in wanted:
        counts, start = collections.Counter(), time.perf_counter()
        for part, (jitted, fn_args) in enumerate(calls[name]):
            with jax.default_device(device):  # Pallas's Triton lowering asks the default device's kind
                hlo = jitted.lower(*fn_args).compile().as_text()
            if args.hlo:
                args.hlo.mkdir(parents=True, exist_ok=True)
                (args.hlo / f"{name}{f'.{part}' if part else ''}.hlo.txt").write_text(hlo)
            computations, entry = parse_computations(hlo)
            counts += count_launches(computations, entry)
        if ptx_dir is not None:  # the PTX files this function's compiles added to the dump
            new = sorted(set(ptx_dir.glob("*.ptx")) - seen)
            seen.update(new)
            dependencies[name] = {}
            for path in new:
                dependencies[name].update(grid_dependency_instructions(path.read_text()))
        seconds = time.perf_counter() - start
        rows[name] = (counts, seconds)
        print(f"{name}: {sum(rows[name][0].values())} kernels (compiled in {seconds:.0f} s)", file=sys.stderr)

    kinds = ["gemm", "fusion", "attention", "triton", "copy"]
    kinds += sorted({k for counts, _ in rows.values() for k in counts} - set(kinds))
    publish(
        f"Kernel launches per call, pi0.5 size, bf16 {setup_label(args.layout, args.attention, kernels_label)}",
        provenance(card=f"Compiled for {args.target.stem} without a GPU (count_kernels.py; no autotuning)")
        + "; batch 1, 3 cameras, 200 text tokens, K=10, h=1.",
        markdown_table(
            ["function", "kernels:", *(f"{k}:" for k in kinds)],
            [[name, sum(counts.values()), *(counts.get(k, 0) for k in kinds)] for name, (counts, _) in rows.items()],
        ),
        args.results,
    )
    if ptx_dir is not None:
        rows_pdl = []
        for name, kernels in dependencies.items():
            unreleased = sorted(k for k, (_, releases) in kernels.items() if not releases)
            rows_pdl.append([
                name, len(kernels), sum(1 for waits, _ in kernels.values() if waits),
                sum(1 for _, releases in kernels.values() if releases), ", ".join(unreleased) or "-",
            ])
        publish(
            f"Programmatic dependent launch in the compiled kernels, pi0.5 size, bf16 "
            f"{setup_label(args.layout, args.attention, kernels_label)}",
            provenance(card=f"Compiled for {args.target.stem} without a GPU (count_kernels.py --grid-dependency)")
            + "; distinct kernels of each function's PTX: those that begin with griddepcontrol.wait (run "
            "only once the kernels before have finished) and those that execute launch_dependents (let "
            "the next kernel launch while they run).",
            markdown_table(
                ["function", "kernels:", "wait:", "release:", "kernels that do not release"], rows_pdl
            ),
            args.results,
        )


if __name__ == "__main__":
    main()
