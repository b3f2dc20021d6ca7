"""The GPU benchmarks, run on the CPU at fixture size the way benchmarks/gpu_plan.sh calls them.

Device leases are rare and short; a benchmark script that broke between two of them would waste
one. These runs check that every flag the plan passes exists, that bench_rolling measures every
row the plan asks for, and that each script's appended table has its rows and its baseline.
"""

import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mosaic_checks import bf16_unit, interpreted

REPO = Path(__file__).resolve().parents[1]
BENCHMARKS = REPO / "benchmarks"
sys.path.insert(0, str(BENCHMARKS))
from bench_grid_barrier import barrier_kernel  # noqa: E402
from bench_persistent_chain import (  # noqa: E402
    parse_tiling, per_call_us, persistent_chain, persistent_chain_ws, swapped_product,
)
from bench_prefill_graphs import parse_variant as parse_option_variant  # noqa: E402
from rolling_variants import parse_variant  # noqa: E402


def run_python(*argv: str, timeout: int = 600) -> subprocess.CompletedProcess:
    """Runs `python ARGV` in benchmarks/ on the CPU the way gpu_plan.sh runs the scripts."""
    env = dict(
        os.environ, JAX_PLATFORMS="cpu", RAVEL_COMMIT="test", PYTHONPATH=f"{REPO}{os.pathsep}{BENCHMARKS}"
    )
    proc = subprocess.run(
        [sys.executable, *argv], capture_output=True, text=True, env=env, cwd=BENCHMARKS, timeout=timeout
    )
    assert proc.returncode == 0, f"{' '.join(argv)[:300]} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc


def run_script(script: str, *args: str, timeout: int = 600) -> subprocess.CompletedProcess:
    return run_python(str(BENCHMARKS / script), *args, timeout=timeout)


# Prints each script's --help as JSON, all in one interpreter: thirteen processes each importing
# jax took 41 s of the suite to read text that argparse writes before any script's work starts.
HELP_PRINTER = """
import contextlib, io, json, runpy, sys
helps = {}
for script in sys.argv[1:]:
    sys.argv = [script, "--help"]
    with contextlib.redirect_stdout(io.StringIO()) as text, contextlib.suppress(SystemExit):
        runpy.run_path(script, run_name="__main__")
    helps[script] = text.getvalue()
print(json.dumps(helps))
"""


def script_helps(scripts: set[str]) -> dict[str, str]:
    """Each script's --help text, read in one process."""
    helps = json.loads(run_python("-c", HELP_PRINTER, *sorted(scripts)).stdout.splitlines()[-1])
    for script, text in helps.items():
        assert "usage:" in text, f"{script} --help printed no usage:\n{text[-2000:]}"
    return helps


def plan_rows() -> str:
    """gpu_plan.sh's $rows: the bench_rolling rows of its part A."""
    rows = ""
    for value in re.findall(r"^rows=(\S+)$", (BENCHMARKS / "gpu_plan.sh").read_text(), flags=re.M):
        rows = value.replace("$rows", rows)
    return rows


def plan_steps() -> list[tuple[str, list[str], dict[str, str]]]:
    """(script, arguments, environment assignments) of every `step` in gpu_plan.sh, with $rows
    expanded; a step may follow `NAME=value` assignments and a subshell's `(cd DIR &&`."""
    text = (BENCHMARKS / "gpu_plan.sh").read_text().replace("\\\n", " ").replace("$rows", plan_rows())
    steps = []
    for line in text.splitlines():
        words = shlex.split(line, comments=True)
        env = {}
        while words and words[0] != "step":
            if words[0] == "(cd" and len(words) > 2 and words[2] == "&&":
                words = words[3:]
            elif re.match(r"^[A-Z_][A-Z0-9_]*=", words[0]):
                name, _, value = words.pop(0).partition("=")
                env[name] = value
            else:
                break
        if words[:1] == ["step"]:
            steps.append((words[3], words[4:], env))
    return steps


def tables(section_text: str) -> list[list[dict[str, str]]]:
    """Every Markdown table in `section_text`, as lists of {column: cell}."""
    found, rows, header = [], None, None
    for line in section_text.splitlines() + [""]:
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if header is None:
                header, rows = cells, []
            elif not set("".join(cells)) <= set("-: "):
                rows.append(dict(zip(header, cells, strict=True)))
        elif header is not None:
            found.append(rows)
            header = None
    return found


def test_plan_passes_only_flags_its_scripts_take():
    steps = plan_steps()
    scripts = {script for script, _, _ in steps}
    assert scripts == {
        "bench_runtime.py", "bench_rolling.py", "profile_rolling.py", "rolling_variants.py",
        "bench_decode_attention.py", "bench_decode_gemms.py", "bench_dispatch.py", "bench_prefill_graphs.py",
        "bench_streams.py", "compare_prefill.py", "bench_prefix_attention.py", "bench_geglu_gemm.py",
        "bench_grid_barrier.py", "bench_persistent_chain.py",
    }
    helps = script_helps(scripts)
    # rolling_variants hands the flags it does not take to bench_rolling.
    helps["rolling_variants.py"] += helps["bench_rolling.py"]
    measured = set(plan_rows().split(","))  # what the next test runs
    for script, args, _ in steps:
        for flag in (a.split("=")[0] for a in args if a.startswith("--")):
            assert re.search(rf"{re.escape(flag)}\b", helps[script]), f"gpu_plan.sh passes {flag} to {script}, which lacks it"
        if "--rows" in args:
            rows = set(args[args.index("--rows") + 1].split(","))
            assert rows <= measured, f"gpu_plan.sh asks {script} for rows {sorted(rows - measured)} that no test runs"


def test_plan_variants_parse_and_their_xla_flags_exist():
    steps = plan_steps()
    variants = {
        script: [args[i + 1] for s, args, _ in steps if s == script for i, a in enumerate(args) if a == "--variant"]
        for script in ("rolling_variants.py", "bench_prefill_graphs.py")
    }
    plan = (BENCHMARKS / "gpu_plan.sh").read_text()
    assert sum(map(len, variants.values())) == plan.count("--variant ") > 0
    # bench_prefill_graphs' variants are compile options, which the CPU client checks by name and value.
    for text in variants["bench_prefill_graphs.py"]:
        _, options = parse_option_variant(text)
        jax.jit(lambda x: x + 1, compiler_options=options or None)(jax.numpy.zeros(1)).block_until_ready()
    flag_sets = {parse_variant(text)[3]: text for text in variants["rolling_variants.py"]}  # each set once
    for _, _, env in steps:  # a step's own XLA_FLAGS=... prefix
        if "XLA_FLAGS" in env:
            flag_sets.setdefault(env["XLA_FLAGS"], f"XLA_FLAGS={env['XLA_FLAGS']}")
    assert sum("XLA_FLAGS=" in line for line in plan.splitlines()) == sum("XLA_FLAGS" in env for _, _, env in steps)
    for flags, text in flag_sets.items():
        if flags:  # XLA aborts on an unknown flag on any platform, so the CPU checks the spelling
            proc = subprocess.run(
                [sys.executable, "-c", "import jax; jax.numpy.zeros(1).block_until_ready()"],
                capture_output=True, text=True, env=dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=flags),
            )
            assert proc.returncode == 0, f"variant {text!r}: {proc.stderr[-500:]}"


def test_bench_rolling_measures_every_row_the_plan_asks_for(tmp_path):
    rows = plan_rows()
    assert len(rows.split(",")) == 9
    results = tmp_path / "RESULTS.md"
    proc = run_script(
        "bench_rolling.py", "--small", "--layout", "serving", "--rows", rows, "--repeats", "2",
        "--prefill-repeats", "1", "--absent-cameras", "right_wrist_0_rgb", "--results", str(results),
    )
    text = results.read_text()
    # Each measured row is reported as it finishes, in the order asked for (a run killed at its
    # time limit keeps the rows before).
    progress = re.findall(r"^(\w+): median ([\d.]+) ms, P95 [\d.]+ ms \(\d+ s with compiles\)$", proc.stderr, re.M)
    assert [name for name, _ in progress] == [r for r in rows.split(",") if r != "first_action_full"]
    assert "commit test" in text
    assert "without right_wrist_0_rgb" in text
    (table,) = tables(text)
    by_name = {row["what"]: row for row in table}
    assert set(by_name) == set(rows.split(","))
    assert by_name["sync_full_10"]["ratio"] == "1.000"
    assert by_name["first_action_full"]["median ms"] == by_name["sync_full_10"]["median ms"]
    assert all(by_name[name]["median ms"] == median for name, median in progress)
    assert all(float(row["median ms"]) > 0 for row in table)


def test_bench_prefill_graphs_times_each_variant_the_two_stages_and_the_encoder_in_three_cases(tmp_path):
    results = tmp_path / "RESULTS.md"
    run_script(
        "bench_prefill_graphs.py", "--small", "--layout", "stacked", "--attention", "xla", "--calls", "2",
        "--rounds", "1", "--variant", "graphs=", "--variant", "no_graphs=xla_gpu_enable_command_buffer=",
        "--stages", "--encoder", "--results", str(results),
    )
    (table,) = tables(results.read_text())
    assert [(row["variant"], row["outputs"]) for row in table] == [
        (variant, case) for case in ("freed", "held", "held, new observation")
        for variant in ("graphs", "no_graphs", "two_stages", "encoder")
    ]
    assert {row["output sum"] for row in table} == {table[0]["output sum"]}  # the same contexts
    assert all(row["ratio to graphs"] == "1.000" for row in table if row["variant"] == "graphs")
    paths = {row["variant"]: row["XLA options added (or path)"] for row in table}
    assert paths["encoder"] == "ContextEncoder"
    assert paths["two_stages"] == "RollingPolicy.encode_context: SigLIP, then the LLM"


def test_bench_runtime_runs_both_designs(tmp_path):
    results = tmp_path / "RESULTS.md"
    run_script(
        "bench_runtime.py", "--small", "--ticks", "20", "--warmup", "5", "--control-hz", "20",
        "--camera-hz", "20", "--pieces", "2", "--threads-pieces", "1", "--results", str(results),
    )
    (table,) = tables(results.read_text())
    assert [row["design"] for row in table] == ["interleaved 2", "threads 1"]
    for row in table:
        assert float(row["rate Hz"]) > 0
        assert int(row["contexts"]) > 0


def test_rolling_variants_and_profile_report_their_tables(tmp_path):
    results = tmp_path / "RESULTS.md"
    run_script(
        "rolling_variants.py", "--variant", "base=stacked", "--variant", "serving=serving",
        "--rows", "rolling_step", "--small", "--repeats", "3", "--prefill-repeats", "1",
        "--results", str(results),
    )
    *variant_tables, summary = tables(results.read_text())
    assert len(variant_tables) == 2
    assert [(row["variant"], row["row"]) for row in summary] == [("base", "rolling_step"), ("serving", "rolling_step")]
    assert summary[0]["ratio to base"] == "1.000"
    assert float(summary[1]["ratio to base"]) > 0

    run_script("profile_rolling.py", "--small", "--layout", "serving", "--steps", "2", "--results", str(results))
    overview, _kernels, _gaps, host = tables(results.read_text())[-4:]
    values = {row["per call"]: float(row["value"]) for row in overview}
    assert values["wall ms (median)"] > 0 and values["wall ms without the profiler (median)"] > 0
    # the jitted step is among the host's events, and no Python frame is
    names = [row["host event (nested events each count in full)"] for row in host]
    assert "PjitFunction(rolling_step)" in names and not any(name.startswith("$") for name in names)


def test_bench_dispatch_times_the_step_beside_calls_of_its_leaves_and_of_many_kernels(tmp_path):
    results = tmp_path / "RESULTS.md"
    run_script(
        "bench_dispatch.py", "--small", "--attention", "xla", "--chains", "1,20", "--repeats", "5",
        "--tail-repeats", "20", "--tail-rounds", "2", "--results", str(results),
    )
    table, tail = tables(results.read_text())
    assert [row["host"] for row in tail] == [
        "as started", "collector stopped", "collector stopped, pinned to one CPU", "as started, is_ready() polled",
        "as started, spin_until_ready (polled, the GIL yielded)",
    ]
    assert "20 calls a host, in turns over 2 rounds" in results.read_text()
    for row in tail:
        assert 0 < float(row["dispatch P50"]) <= float(row["dispatch max"])
        assert float(row["dispatch P50"]) <= float(row["wall P50"]) <= float(row["wall P95"]) <= float(row["wall max"])
    rows = {row["variant"]: row for row in table}
    assert list(rows) == [
        "rolling_step", "rolling_step_step_params", "step_args_noop", "one_arg_noop", "chain_1", "chain_20"
    ]
    assert rows["step_args_noop"]["argument leaves"] == rows["rolling_step"]["argument leaves"]
    assert int(rows["rolling_step_step_params"]["argument leaves"]) < int(rows["rolling_step"]["argument leaves"])
    assert rows["rolling_step_step_params"]["kernels"] == rows["rolling_step"]["kernels"]
    assert int(rows["rolling_step"]["argument leaves"]) > 40 and rows["one_arg_noop"]["argument leaves"] == "1"
    assert rows["step_args_noop"]["kernels"] == rows["one_arg_noop"]["kernels"] == "1"
    assert int(rows["chain_20"]["kernels"]) >= 20 > int(rows["chain_1"]["kernels"])
    assert all(0 < float(row["dispatch ms"]) <= float(row["wall ms"]) for row in table)


def test_profile_call_latencies_time_each_call_to_its_first_kernel_and_from_its_last():
    from profile_rolling import CALL_ANNOTATION, call_latencies

    def kernels(t0, first, last):  # a call's two kernels, [t0 + first, +5) and [.., t0 + last)
        return [{"name": "a", "ts": t0 + first, "dur": 5.0}, {"name": "b", "ts": t0 + last - 3, "dur": 3.0}]

    calls = [{"name": CALL_ANNOTATION, "ts": t0} for t0 in (1000.0, 0.0, 2000.0)]
    events = kernels(0.0, 100, 500) + kernels(2000.0, 300, 800) + kernels(1000.0, 200, 600)
    # walls 0.6, 0.7 and 1.0 ms: 100, 100 and 200 us after the last kernels' ends
    to_first, after_last = call_latencies(events, calls, [0.6, 0.7, 1.0])
    assert (to_first, after_last) == (200.0, 100.0)
    with pytest.raises(ValueError, match="6 kernel events, 3 calls and 2 wall times do not match"):
        call_latencies(events, calls, [0.6, 0.7])


def test_profile_kernel_gaps_charge_each_idle_gap_to_the_kernel_after_it():
    from profile_rolling import kernel_gaps

    def call(t0):  # kernels a [0, 10), b [12, 20), c [25, 26), a [26, 30) after t0
        return [
            {"name": "a", "ts": t0, "dur": 10.0}, {"name": "b", "ts": t0 + 12, "dur": 8.0},
            {"name": "c", "ts": t0 + 25, "dur": 1.0}, {"name": "a", "ts": t0 + 26, "dur": 4.0},
        ]

    # two calls 1000 us apart: the gap between them is no kernel's
    span, gaps = kernel_gaps(call(1000.0) + call(0.0), 2)
    assert span == 30.0
    assert gaps == [("c", 2, 10.0), ("b", 2, 4.0), ("a", 2, 0.0)]
    with pytest.raises(ValueError, match="7 kernel events do not split into 2 calls"):
        kernel_gaps(call(0.0) + call(100.0)[:3], 2)


def test_bench_decode_attention_checks_each_kernel_then_reports_ratios(tmp_path):
    results = tmp_path / "RESULTS.md"
    run_script(
        "bench_decode_attention.py", "--layers", "2", "--repeats", "2", "--keys", "64,256",
        "--interpret", "--results", str(results),
    )
    (table,) = tables(results.read_text())
    assert [row["variant"] for row in table] == ["xla", "pallas_64", "pallas_256"]
    assert table[0]["ratio to xla"] == "1.000" and table[0]["max abs diff"] == "0.0e+00"
    for row in table[1:]:
        assert 0 < float(row["max abs diff"]) < 3e-2  # bf16 rounding, not a wrong block
        assert float(row["per layer us"]) == pytest.approx(float(row["median us"]) / 2, abs=0.05)


def test_bench_prefix_attention_checks_each_tiling_then_reports_ratios(tmp_path):
    results = tmp_path / "RESULTS.md"
    run_script(
        "bench_prefix_attention.py", "--tokens", "100", "--heads", "2", "--head-dim", "64", "--layers", "2",
        "--repeats", "1", "--tilings", "64x2,64x3", "--interpret", "--results", str(results),
    )
    (table,) = tables(results.read_text())
    assert [row["variant"] for row in table] == ["xla", "mosaic_64x2", "mosaic_64x3"]
    openpi_error = float(re.search(r"openpi's bf16 einsums: ([0-9.e+-]+)\)", results.read_text()).group(1))
    assert table[0]["ratio to xla"] == "1.000" and float(table[0]["error"]) == openpi_error
    for row in table[1:]:
        assert 0 < float(row["error"]) <= 1.25 * openpi_error  # bf16 rounding, not a lost block


def test_bench_geglu_gemm_checks_each_tiling_then_reports_ratios(tmp_path):
    results = tmp_path / "RESULTS.md"
    run_script(
        "bench_geglu_gemm.py", "--tokens", "300", "--width", "128", "--ffw", "256", "--layers", "2",
        "--repeats", "1", "--tilings", "64x64x4,64x64x4c2", "--interpret", "--results", str(results),
    )
    (table,) = tables(results.read_text())
    assert [row["variant"] for row in table] == ["cublas", "kernel_64x64x4", "kernel_64x64x4c2"]
    cublas_error = float(table[0]["error"])
    assert table[0]["ratio to cublas"] == "1.000" and 0 < cublas_error < 0.1
    for row in table[1:]:
        assert 0 < float(row["error"]) <= 1.25 * cublas_error  # bf16 rounding, not a lost block
        assert row["GPU us per layer"] == ""  # no GPU here


def test_bench_grid_barrier_lowers_each_barrier_for_cuda_without_a_gpu(tmp_path):
    results = tmp_path / "RESULTS.md"
    run_script("bench_grid_barrier.py", "--barriers", "0,3", "--programs", "8", "--results", str(results))
    (table,) = tables(results.read_text())
    assert [(row["barrier"], row["barriers"], row["GPU us a call"]) for row in table] == [
        (kind, count, "lowered") for kind in ("master", "flat") for count in ("0", "3")
    ]
    assert "8 programs" in results.read_text()


def test_grid_barrier_refuses_an_unknown_kind_and_a_single_program():
    with pytest.raises(ValueError, match="'ring' is not one of"):
        barrier_kernel("ring", 8, 1)
    with pytest.raises(ValueError, match="at least 2 programs, got 1"):
        barrier_kernel("flat", 1, 1)


def _bf16_rounded_chain(xt0, wt):
    """Every layer's W^T @ x^T rounded to bf16, the next layer reading the first K rows."""
    outs, xt = [], xt0
    for layer in range(wt.shape[0]):
        outs.append(jnp.dot(wt[layer], xt, preferred_element_type=jnp.float32).astype(xt0.dtype))
        xt = outs[-1][: xt0.shape[0]]
    return np.asarray(jnp.stack(outs).astype(jnp.float32))


def _within_a_bf16_unit(out, expected):
    """Equal but where float32 summation order flips a bf16 rounding: by one unit there."""
    difference = np.abs(out - expected)
    assert np.all(difference <= bf16_unit(np.maximum(np.abs(out), np.abs(expected)))), float(difference.max())
    assert np.mean(difference == 0) > 0.97


def test_persistent_chain_kernels_give_the_chained_products_interpreted():
    """Interpreted: one swap-AB product (4 programs, the first 128 of x^T's 192 rows read) and
    both persistent kernels over 3 layers, whose weight rings and reloads of each layer's x^T
    are checked at one program (the interpreter has no semaphores, so no barrier), each against
    XLA's products rounded to bf16."""
    kx, kw = jax.random.split(jax.random.key(3))
    xt = jax.random.normal(kx, (192, 16)).astype(jnp.bfloat16)
    wt = (jax.random.normal(kw, (2, 256, 128)) / 12).astype(jnp.bfloat16)  # [L, N, K]
    chain_xt = xt[:64]
    chain_wt = (jax.random.normal(kw, (3, 64, 64)) / 8).astype(jnp.bfloat16)
    with interpreted():
        product = np.asarray(swapped_product(xt, wt, 1, depth=32, stages=2).astype(jnp.float32))
        chain = np.asarray(persistent_chain(chain_xt, chain_wt, depth=32, stages=2, barrier=False).astype(jnp.float32))
        # 4 steps a layer through 3 slots: the loads warpgroup's ring wraps within and across layers
        ring = np.asarray(persistent_chain_ws(chain_xt, chain_wt, depth=16, stages=3, barrier=False).astype(jnp.float32))
    expected = np.asarray(jnp.dot(wt[1], xt[:128], preferred_element_type=jnp.float32).astype(jnp.bfloat16).astype(jnp.float32))
    assert product.shape == (256, 16)
    _within_a_bf16_unit(product, expected)
    assert chain.shape == (3, 64, 16)
    _within_a_bf16_unit(chain, _bf16_rounded_chain(chain_xt, chain_wt))
    assert not np.allclose(chain[2], chain[1])  # each layer wrote its own product
    _within_a_bf16_unit(ring, _bf16_rounded_chain(chain_xt, chain_wt))


def test_per_call_us_splits_a_profile_by_its_kernel_count_not_by_its_gaps():
    # Two calls of two kernels; the first call's host left the GPU idle 40 us between them.
    events = [
        {"ts": 0.0, "dur": 1.0}, {"ts": 41.0, "dur": 100.0},
        {"ts": 300.0, "dur": 1.0}, {"ts": 301.0, "dur": 100.0},
    ]
    assert per_call_us(events, 2) == (pytest.approx((141 + 101) / 2), pytest.approx(101))
    with pytest.raises(ValueError, match="3 kernel events do not split into 2 calls of equal length"):
        per_call_us(events[:3], 2)


def test_persistent_chain_refuses_what_it_cannot_tile():
    with pytest.raises(ValueError, match="is not DEPTHxSTAGES"):
        parse_tiling("256-4")
    with pytest.raises(ValueError, match="at least 2 stages"):
        parse_tiling("256x1")
    xt = jnp.zeros((128, 16), jnp.bfloat16)
    with pytest.raises(ValueError, match="N = 100 must be a multiple of 64"):
        persistent_chain(xt, jnp.zeros((2, 100, 128), jnp.bfloat16), depth=64, stages=2)
    with pytest.raises(ValueError, match="need K = 128 <= N"):
        persistent_chain(xt, jnp.zeros((2, 64, 128), jnp.bfloat16), depth=64, stages=2)


def test_bench_persistent_chain_lowers_every_chain_for_cuda_without_a_gpu(tmp_path):
    results = tmp_path / "RESULTS.md"
    run_script(
        "bench_persistent_chain.py", "--layers", "2", "--width", "128", "--columns", "256",
        "--tilings", "64x2,128x3", "--results", str(results),
    )
    (table,) = tables(results.read_text())
    assert [(row["chain"], row["wall ms"]) for row in table] == [
        (name, "lowered") for name in (
            "xla", *(f"{kind} {tiling}" for tiling in ("64x2", "128x3")
                     for kind in ("kernels", "persistent", "persistent, loads warpgroup"))
        )
    ]


def test_bench_decode_gemms_checks_each_kernel_then_reports_ratios(tmp_path):
    results = tmp_path / "RESULTS.md"
    run_script(
        "bench_decode_gemms.py", "--layers", "2", "--repeats", "1", "--products", "gate_up,down",
        "--blocks", "32x256,16x512", "--interpret", "--results", str(results),
    )
    (table,) = tables(results.read_text())
    assert [(row["product"], row["variant"]) for row in table] == [
        (product, variant) for product in ("gate_up", "down") for variant in ("xla", "pallas_32x256", "pallas_16x512")
    ]
    for row in table:
        if row["variant"] == "xla":
            assert row["ratio to xla"] == "1.000" and row["max rel diff"] == "0.0e+00"
        else:
            assert 0 < float(row["max rel diff"]) < 5e-2  # bf16 rounding, not a wrong layer or block
        # No GPU here: no kernel time, and the ratio is of the host medians (xla's, the product's first row)
        assert row["GPU us per layer"] == ""
        xla = next(r for r in table if r["product"] == row["product"] and r["variant"] == "xla")
        assert float(row["ratio to xla"]) == pytest.approx(float(row["median us"]) / float(xla["median us"]), abs=2e-3)


def test_bench_streams_times_every_variant_and_the_chained_ones_agree(tmp_path):
    results = tmp_path / "RESULTS.md"
    run_script(
        "bench_streams.py", "--chain", "4", "--layers", "2", "--width", "64", "--repeats", "2",
        "--results", str(results),
    )
    (table,) = tables(results.read_text())
    rows = {row["variant"]: row for row in table}
    assert len(rows) == 9 and "chain with a GEMM per layer on stream 1, CONCURRENT" in rows
    chained = {row["output sum"] for label, row in rows.items() if label.startswith("chain with") or "after" in label}
    alone = {row["output sum"] for label, row in rows.items() if label.startswith("chain alone")}
    assert len(chained) == 1 and len(alone) == 1 and chained != alone
    assert all(0 < float(row["median ms"]) <= float(row["P95 ms"]) for row in table)


def test_compare_prefill_reports_both_outputs_and_rejects_one_option(tmp_path):
    results = tmp_path / "RESULTS.md"
    # On the CPU both options compile alike (the bias barrier changes no value): no difference.
    run_script(
        "compare_prefill.py", "--small", "--layout", "serving", "--prefill-gemms", "cublas,autotuned",
        "--batch", "3", "--param-dtype", "float32", "--results", str(results),
    )
    assert "batch 3, 3 cameras, 200 text tokens, random float32 weights" in results.read_text()
    (table,) = tables(results.read_text())
    assert [row["output"] for row in table] == ["KV cache", "first step's actions"]
    assert all(float(row["largest value"]) > 0 and float(row["largest difference"]) == 0 for row in table)
    proc = subprocess.run(
        [sys.executable, str(BENCHMARKS / "compare_prefill.py"), "--small", "--prefill-gemms", "cublas"],
        capture_output=True, text=True, cwd=BENCHMARKS, timeout=300,
        env=dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=f"{REPO}{os.pathsep}{BENCHMARKS}"),
    )
    assert proc.returncode != 0 and "give two of" in proc.stderr
