"""What the tests of the Mosaic GPU kernels share: running them interpreted on the CPU, and
bfloat16's rounding unit to compare their outputs with XLA's."""

import numpy as np
from jax.experimental.pallas import mosaic_gpu as plgpu


def interpreted():
    """Pallas's GPU interpret mode: Mosaic GPU kernels run on the CPU, threads, shared memory
    and barriers simulated (semaphores across programs not)."""
    return plgpu.force_gpu_interpret_mode(plgpu.InterpretGPUParams())


def bf16_unit(values: np.ndarray) -> np.ndarray:
    """One unit in the last place of bfloat16 (8 significant bits) at each |value|."""
    _, exponent = np.frexp(np.abs(values))
    return np.ldexp(1.0, exponent - 8)
