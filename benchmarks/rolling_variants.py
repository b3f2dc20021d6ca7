"""Rolling-inference latency under several layouts, attentions and XLA flag sets, side by side.

Each variant runs benchmarks/bench_rolling.py in its own process (XLA reads XLA_FLAGS once per
process), appends its table to --results, and the summary printed (and appended) last gives each row's median
and P95 with the ratio to the first variant, the baseline measured in the same run.

A variant is `label=layout[/attention][:FLAGS]`: layout stacked or serving, attention xla
(default), cudnn or pallas, FLAGS being XLA_FLAGS verbatim, e.g.
  base=stacked  serving=serving  cudnn=serving/cudnn  while_graph=stacked:--xla_gpu_enable_command_buffer=FUSION,WHILE
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from report import markdown_table, provenance, publish

from ravel_jax.models.serving import ATTENTION_IMPLEMENTATIONS

HERE = Path(__file__).resolve().parent


def parse_variant(text: str) -> tuple[str, str, str, str]:
    """'label=layout[/attention][:flags]' -> (label, layout, attention, flags)."""
    label, sep, rest = text.partition("=")
    spec, _, flags = rest.partition(":")
    layout, _, attention = spec.partition("/")
    attention = attention or "xla"
    if not sep or not label or layout not in ("stacked", "serving") or attention not in ATTENTION_IMPLEMENTATIONS:
        raise SystemExit(
            f"--variant {text!r}: expected label=stacked|serving[/{'|'.join(ATTENTION_IMPLEMENTATIONS)}][:XLA_FLAGS]"
        )
    return label, layout, attention, flags


def run_variant(label, layout, attention, flags, rows, extra, results, timeout) -> dict | str:
    """The variant's {row: {median, p95, max}}, or the reason it produced none."""
    with tempfile.NamedTemporaryFile(suffix=".json") as out:
        cmd = [sys.executable, str(HERE / "bench_rolling.py"), "--layout", layout,
               "--attention", attention, "--label", f"{label}{': ' + flags if flags else ''}",
               "--json", out.name, *extra]
        if rows:
            cmd += ["--rows", rows]
        if results:
            cmd += ["--results", results]
        env = dict(os.environ, XLA_FLAGS=" ".join(filter(None, [os.environ.get("XLA_FLAGS", ""), flags])))
        try:
            proc = subprocess.run(cmd, env=env, timeout=timeout)
        except subprocess.TimeoutExpired:
            return f"timed out after {timeout} s"
        if proc.returncode != 0:
            return f"exit status {proc.returncode}"
        return json.loads(Path(out.name).read_text())


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variant", action="append", required=True, help="label=layout[/attention][:XLA_FLAGS]")
    parser.add_argument("--rows", default="rolling_step", help="bench_rolling --rows")
    parser.add_argument("--results", help="Markdown file each variant appends its table to")
    parser.add_argument("--timeout", type=int, default=300, help="seconds per variant")
    args, extra = parser.parse_known_args(argv)

    variants = [parse_variant(v) for v in args.variant]
    measured = {}
    for label, layout, attention, flags in variants:
        measured[label] = run_variant(
            label, layout, attention, flags, args.rows, extra, args.results, args.timeout
        )
        print(f"[{label}] {measured[label] if isinstance(measured[label], str) else 'done'}", flush=True)

    base_label = variants[0][0]
    base = measured[base_label] if isinstance(measured[base_label], dict) else {}
    table_rows = []
    for label, layout, attention, flags in variants:
        result = measured[label]
        if isinstance(result, str):
            table_rows.append([label, layout, attention, flags, "-", result, "", ""])
            continue
        for row, stats in result.items():
            ratio = f"{stats['median'] / base[row]['median']:.3f}" if row in base else ""
            table_rows.append(
                [label, layout, attention, flags, row, f"{stats['median']:.3f}", f"{stats['p95']:.3f}", ratio]
            )
    publish(
        f"Rolling-inference variants, ratios to {base_label}",
        f"{provenance()}; each variant in its own process (rolling_variants.py), its own table above.",
        markdown_table(
            ["variant", "layout", "attention", "XLA flags", "row", "median ms:", "P95 ms:", f"ratio to {base_label}:"],
            table_rows,
        ),
        args.results,
    )

if __name__ == "__main__":
    main()
