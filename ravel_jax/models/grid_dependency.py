"""Programmatic dependent launch (PDL) from the Pallas kernels: a kernel's programs let the
next kernel launch while they run.

jax 0.11.2 turns PDL on (`--xla_gpu_enable_pdl`, `--xla_gpu_enable_pdl_launch`), and XLA
begins every kernel it compiles with `griddepcontrol.wait`, the Pallas kernels' Triton
included: nothing in a kernel runs before the kernels it follows have finished and their
writes are visible. A kernel launched so may be placed on the SMs, up to that wait, once every
program of the kernel before it has executed `griddepcontrol.launch_dependents` or exited.
XLA's GEMM fusions execute it; the Pallas kernels did not, so each kernel after them launched
only as their last programs exited (benchmarks/count_kernels.py --grid-dependency reads this
off the compiled PTX; benchmarks/RESULTS.md, "Programmatic dependent launch in the compiled
step").

`release_dependents` executes it in a program right after that wait, so that the next
kernel's programs can be launched and reach their own wait while this kernel still runs. It
cannot change a result: the dependent's wait still holds it until this whole kernel is done.
It is behind `EARLY_RELEASE` (the benchmarks' --early-release), off since it did not pay.
griddepcontrol is PTX for sm_90 (Hopper) and newer: on an older GPU the release does not
assemble, so leave EARLY_RELEASE off there.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.experimental.pallas import triton as plgpu

# Read when the kernels are traced (as decode_gemms.LAYER_TILINGS). Off: on an H100 it shortened
# the step's GPU span by 1.6% and left the step within the noise (benchmarks/RESULTS.md, "parts
# Q, R and S").
EARLY_RELEASE = False


def release_dependents(value, *, interpret: bool):
    """`value` (an int32 scalar of the kernel, such as a program id), passed through inline PTX
    that first executes griddepcontrol.launch_dependents, when EARLY_RELEASE is set and the
    kernel is compiled (the interpreter runs no PTX). Whatever uses the value (a block's
    offset, so its loads) comes after the instruction."""
    if not EARLY_RELEASE or interpret:
        return value
    # Every thread of the program executes it; repeats have no further effect.
    [passed] = plgpu.elementwise_inline_asm(
        "griddepcontrol.launch_dependents;\n\tmov.u32 $0, $1;",
        args=[jnp.full((1,), value, jnp.int32)],
        constraints="=r,r",
        pack=1,
        result_shape_dtypes=[jax.ShapeDtypeStruct((1,), jnp.int32)],
    )
    return jnp.sum(passed)  # a scalar again (Triton's inline assembly takes and makes tensors)
