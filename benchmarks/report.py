"""What every benchmark here reports the same way: where and when it ran, and its tables.

Each benchmark prints a Markdown section (a `### title`, a line of provenance and conditions, a
table) and appends it to a results file (benchmarks/RESULTS.md in practice) when given one.
Provenance is the card, the date, the commit and jax's version, written one way everywhere:

  commit: $RAVEL_COMMIT if set (the device machine's copy of the tree has no .git), else this
    checkout's short hash, else "unknown";
  card: the GPU's name from nvidia-smi, else jax's first device kind.
"""

from __future__ import annotations

import datetime
import os
import subprocess
from pathlib import Path
from typing import Iterable, Sequence

import jax

HERE = Path(__file__).resolve().parent


def commit() -> str:
    """The commit measured: $RAVEL_COMMIT, else `git rev-parse --short HEAD`, else "unknown"."""
    named = os.environ.get("RAVEL_COMMIT")
    if named:
        return named
    try:
        return subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True, cwd=HERE
        ).stdout.strip() or "unknown"
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def card_name() -> str:
    """The first GPU's name as nvidia-smi gives it, else jax's first device kind."""
    try:
        return subprocess.run(
            ["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"],
            capture_output=True, text=True, check=True,
        ).stdout.strip().splitlines()[0]
    except (OSError, subprocess.CalledProcessError, IndexError):
        return jax.devices()[0].device_kind


def provenance(card: str | None = None) -> str:
    """"<card>, <date>, commit <hash>, jax <version>"; `card` defaults to `card_name()`."""
    card = card_name() if card is None else card
    return f"{card}, {datetime.date.today().isoformat()}, commit {commit()}, jax {jax.__version__}"


def markdown_table(columns: Sequence[str], rows: Iterable[Sequence[object]]) -> str:
    """A Markdown table. A column named with a trailing ":" is right-aligned (numbers), e.g.
    ("what", "median ms:"); cells are written with str(), so format numbers before."""
    names = [c[:-1] if c.endswith(":") else c for c in columns]
    rules = ["---:" if c.endswith(":") else "---" for c in columns]
    lines = [f"| {' | '.join(names)} |", f"| {' | '.join(rules)} |"]
    for row in rows:
        if len(row) != len(columns):
            raise ValueError(f"table row {list(row)}: {len(row)} cells for {len(columns)} columns {names}")
        lines.append(f"| {' | '.join(str(cell) for cell in row)} |")
    return "\n".join(lines) + "\n"


def publish(title: str, preamble: str, tables: str | Sequence[str], results: str | Path | None) -> str:
    """Prints the section `### title`, `preamble`, then the tables, and appends it to `results`
    (when given; the file is created if missing, never truncated). Returns the section."""
    tables = [tables] if isinstance(tables, str) else list(tables)
    section = f"\n### {title}\n\n{preamble}\n\n" + "\n".join(tables)
    print(section, flush=True)
    if results:
        with open(results, "a") as f:
            f.write(section)
    return section
