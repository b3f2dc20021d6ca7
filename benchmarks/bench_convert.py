"""Full-size pi0.5 conversion: wall time and peak host memory (RSS) of both directions.

    .venv/bin/python benchmarks/bench_convert.py [--dtype bfloat16|float32] [--workdir DIR]

1. A random pi0.5 tree at openpi's production shapes (gemma_2b + gemma_300m + So400m/14, vocab
   257152; 3,353,433,872 parameters; shapes from the fixture's params_openpi_reference_sizes.txt)
   is written with `openpi.write_params` in a child process, one lazily drawn leaf at a time.
2. `ravel-convert to-pytorch` and then `to-openpi` run, each in its own child process that
   reports its wall time and its peak RSS (`ru_maxrss`), so that neither the generator nor
   the other direction counts.
3. A line per direction is appended to benchmarks/RESULTS.md with machine, date and commit,
   and the peak RSS as a fraction of the weights.

The weights take 6.7 GB in bfloat16, 13.4 GB in float32. Both directions stream leaf by leaf:
to-pytorch reads one orbax leaf and writes its torch tensors; to-openpi assembles one JAX leaf
from its torch tensors when `openpi.write_params` stores it, so neither holds the whole tree.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import pathlib
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time

import ml_dtypes
import numpy as np
from report import markdown_table, provenance, publish

REPO = pathlib.Path(__file__).resolve().parents[1]
SIZES = REPO.parent / "shared" / "fixtures" / "openpi_pi05_dummy" / "params_openpi_reference_sizes.txt"
RESULTS = REPO / "benchmarks" / "RESULTS.md"


def production_shapes() -> dict[str, tuple[int, ...]]:
    """Path -> shape of openpi's production pi0.5 (the listing's second section)."""
    section = SIZES.read_text().split("## production size")[1]
    shapes = {}
    for line in section.splitlines()[1:]:
        if line and not line.startswith("#"):
            path, shape, _ = line.split("\t")
            shapes[path] = tuple(int(d) for d in shape.strip("()").split(",") if d.strip())
    return shapes


def generate(out: pathlib.Path, dtype: str) -> None:
    """Writes the random full-size checkpoint (params/ only) to `out`, one leaf in memory."""
    from ravel_jax.checkpoints import openpi

    dt = np.dtype(np.float32 if dtype == "float32" else ml_dtypes.bfloat16)

    def draw(index: int, shape: tuple[int, ...]) -> np.ndarray:
        # small normal values, drawn in float32 chunks to bound the temporary memory
        rng = np.random.default_rng([0, index])
        leaf = np.empty(shape, dt)
        rows = leaf.reshape(-1)
        for start in range(0, rows.size, 1 << 26):
            stop = min(rows.size, start + (1 << 26))
            rows[start:stop] = rng.standard_normal(stop - start, np.float32) * 0.02
        return leaf

    flat = {
        path: openpi.LazyLeaf(shape, dt, functools.partial(draw, index, shape))
        for index, (path, shape) in enumerate(production_shapes().items())
    }
    out.mkdir(parents=True)
    openpi.write_params(out / "params", openpi.unflatten(flat), progress=True)


def child(argv: list[str]) -> None:
    """Runs one ravel-convert command and prints {"seconds", "peak_rss_bytes"} as JSON."""
    from convert import cli

    start = time.perf_counter()
    status = cli.main(argv)
    seconds = time.perf_counter() - start
    if status:
        sys.exit(status)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux reports KiB
    print(json.dumps({"seconds": seconds, "peak_rss_bytes": peak}))


def _run_child(*argv: str) -> dict:
    run = subprocess.run(
        [sys.executable, __file__, "--child", *argv], capture_output=True, text=True, cwd=REPO
    )
    if run.returncode:
        raise SystemExit(f"child {' '.join(argv)} failed:\n{run.stdout}\n{run.stderr}")
    return json.loads(run.stdout.strip().splitlines()[-1])


def _machine() -> str:
    cpu = next(
        (line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name")),
        platform.processor(),
    )
    memory = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return f"{cpu}, {os.cpu_count()} cores, {memory:.0f} GiB RAM, CPU only"


def _size(path: pathlib.Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dtype", choices=("bfloat16", "float32"), default="bfloat16")
    parser.add_argument("--workdir", help="scratch directory (default: a temporary one)")
    args = parser.parse_args()
    work = pathlib.Path(args.workdir or tempfile.mkdtemp(prefix="bench_convert_"))
    ckpt, torch_dir, back = work / "ckpt", work / "pt", work / "back"
    try:
        start = time.perf_counter()
        subprocess.run([sys.executable, __file__, "--generate", str(ckpt), args.dtype], check=True, cwd=REPO)
        print(f"random tree written in {time.perf_counter() - start:.0f} s")
        to_pt = _run_child("to-pytorch", str(ckpt), str(torch_dir), "--quiet")
        to_jax = _run_child("to-openpi", str(torch_dir), str(back), "--quiet")
        weights = sum(math.prod(s) for s in production_shapes().values())
        weight_bytes = weights * (4 if args.dtype == "float32" else 2)
        publish(
            f"ravel-convert, full pi0.5 ({weights:,} params, {args.dtype})",
            f"{provenance(card=_machine())}. Weights {weight_bytes / 2**30:.2f} GiB. Each direction "
            "ran in its own process.",
            markdown_table(
                ["direction", "wall time", "peak RSS", "peak / weights", "output size"],
                [
                    [
                        name, f"{result['seconds']:.0f} s", f"{result['peak_rss_bytes'] / 2**30:.2f} GiB",
                        f"{result['peak_rss_bytes'] / weight_bytes:.2f}x", f"{_size(output) / 2**30:.2f} GiB",
                    ]
                    for name, result, output in (("to-pytorch", to_pt, torch_dir), ("to-openpi", to_jax, back))
                ],
            ),
            RESULTS,
        )
    finally:
        if not args.workdir:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    if sys.argv[1:2] == ["--child"]:
        child(sys.argv[2:])
    elif sys.argv[1:2] == ["--generate"]:
        generate(pathlib.Path(sys.argv[2]), sys.argv[3])
    else:
        main()
