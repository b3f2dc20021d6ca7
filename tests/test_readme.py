"""The README's Python example runs as written and prints what it says."""

import contextlib
import io
import pathlib
import re

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"


def python_example() -> str:
    text = README.read_text()
    start = text.index("## Use it from Python")
    block = re.search(r"\n((?:    .*\n|\n)+)", text[start:]).group(1)
    return "\n".join(line[4:] for line in block.splitlines())


def test_readme_example_runs_and_prints_the_shapes_it_promises():
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(python_example(), str(README), "exec"), {})
    assert out.getvalue().split("\n")[:2] == ["(10, 8)", "(1, 1, 8)"]


def test_main_command_prints_actions_and_timings(capsys):
    """`ravel-sample`, the README's main command, on the bundled checkpoint."""
    from eval.sample import main

    main(["--repeats", "1"])
    out = capsys.readouterr().out
    assert "model: pi05, 616,720 parameters, bfloat16" in out
    assert "actions [10 x 8]:" in out
    assert "warm infer median" in out
