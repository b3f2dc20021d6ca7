"""The action expert's matrix products in a cached call alone: XLA against the Pallas kernels of
`ravel_jax.models.decode_gemms`, over their block sizes.

At pi0.5 size (bf16, 10 rows: batch 1 x 10 tokens, 18 layers of width 1024), each product runs
for all 18 layers in one jit, each layer reading its slice of one weight stack, as a rolling
step does:

  qkv       norm(x) @ W_qkv, RoPE      [10, 1024] x [1024, 2560] (8 q heads, 1 k, 1 v of 256)
  gate_up   GeGLU of norm(x) @ W_gu    [10, 1024] x [1024, 2 x 4096]
  out       x + gate * (h @ W_out)     [10, 2048] x [2048, 1024]
  down      x + gate * (h @ W_down)    [10, 4096] x [4096, 1024]

`xla` is the model's einsum path (the adaRMS norm, the product and the gated residual as jnp
ops, which XLA compiles to a GEMM and fusions); `pallas_NxK` the kernel with N output columns
and K inner elements per program step (`sS`, `wW`, `kP` suffixes: S pipeline stages, W
warps, P programs splitting the inner dimension, `decode_gemms.Tiling`), `pallas_NxKt` the
same on the weights stored transposed ([L, columns, inner]: each program's tile rows are runs
of K contiguous elements, against N in the stored layout). A variant whose kernel fails to
compile is reported as failed, and the others still run. Checked first: each variant's last
layer against xla's (bf16; the kernels round once, XLA after each op: the largest difference
relative to max(|xla|, 1)). Timed: the host clock around each call with
`block_until_ready`, after warm-up (median and P95 of the 18 layers' call), and on a GPU the
kernels' own time from a profiler trace, per layer; the weights' bytes over that time and the
ratio to xla, measured in the same run. The host clock carries about 15 us a layer of dispatch
(H100, fa20800), enough to hide the tilings' differences.

  python benchmarks/bench_decode_gemms.py --repeats 300 --results benchmarks/RESULTS.md
"""

from __future__ import annotations

import argparse
import functools
import re
import statistics
import tempfile

import jax
import jax.numpy as jnp
import numpy as np
from bench_decode_attention import timed
from profile_rolling import gpu_kernel_events
from report import markdown_table, provenance, publish

from ravel_jax.models.decode_gemms import Rope, Tiling, matmul_residual, norm_matmul, split_counters
from ravel_jax.models.gemma import apply_rope, rms_normalize

LAYERS, ROWS, WIDTH, HEADS, HEAD_DIM, MLP = 18, 10, 1024, 8, 256, 4096
POSITIONS = np.arange(ROWS, dtype=np.int32) + 968  # the suffix after the prefix
# Of |diff| / max(|xla|, 1). XLA's bf16 GeGLU (three roundings) is itself 2.8e-2 from the float32
# one, the kernel's 3.9e-3; a wrong layer or column block moves it by ~1.
TOLERANCE = 5e-2
# product: (inner dimension, weight columns, GeGLU, normed input)
PRODUCTS = {
    "qkv": (WIDTH, (HEADS + 2) * HEAD_DIM, False, True),
    "gate_up": (WIDTH, 2 * MLP, True, True),
    "out": (2 * WIDTH, WIDTH, False, False),
    "down": (MLP, WIDTH, False, False),
}


def inputs(product: str, layers: int, seed: int = 0):
    """(x [10, 1024], modulation [L, 10, 3072], w [L, inner, columns], h [10, inner]) in bf16."""
    inner, columns, _, _ = PRODUCTS[product]
    keys = jax.random.split(jax.random.key(seed), 4)
    x = jax.random.normal(keys[0], (ROWS, WIDTH), jnp.bfloat16)
    modulation = (0.3 * jax.random.normal(keys[1], (layers, ROWS, 3 * WIDTH))).astype(jnp.bfloat16)
    w = (jax.random.normal(keys[2], (layers, inner, columns)) / np.sqrt(inner)).astype(jnp.bfloat16)
    h = jax.random.normal(keys[3], (ROWS, inner), jnp.bfloat16)
    return x, modulation, w, h


def xla_product(product: str, x, modulation, w, h, layer: int):
    """The model's einsum-path ops for one layer (gemma.AdaRMSNorm, FeedForward, gated_residual)."""
    _, _, geglu, normed = PRODUCTS[product]
    scale, shift, gate = jnp.split(modulation[layer], 3, axis=-1)
    if not normed:
        return x + jnp.dot(h, w[layer]) * gate
    y = (rms_normalize(x) * (1 + scale) + shift).astype(x.dtype)
    out = jnp.dot(y, w[layer])
    if product == "qkv":  # gemma.Attention: RoPE on q and k, q scaled
        heads = out.reshape(1, ROWS, -1, HEAD_DIM)
        positions = jnp.asarray(POSITIONS)[None]
        q = apply_rope(heads[:, :, :HEADS], positions) * jnp.asarray(HEAD_DIM**-0.5, x.dtype)
        k = apply_rope(heads[:, :, HEADS : HEADS + 1], positions)
        return jnp.concatenate([q, k, heads[:, :, HEADS + 1 :]], axis=2).reshape(ROWS, -1)
    if not geglu:
        return out
    g, u = jnp.split(out, 2, axis=-1)
    return jax.nn.gelu(g, approximate=True) * u


def pallas_product(product: str, x, modulation, w, h, layer: int, *, tiling, transposed, interpret):
    """The kernel's product; with `transposed`, w comes [L, columns, inner]."""
    _, _, geglu, normed = PRODUCTS[product]
    blocks = dict(tiling=tiling, transposed=transposed, counters=split_counters(), interpret=interpret)
    if product == "qkv":
        rope = Rope(jnp.asarray(POSITIONS), HEAD_DIM, HEADS, 1)
        return norm_matmul(x, modulation, w, layer, rope=rope, **blocks)[0]
    if normed:
        return norm_matmul(x, modulation, w, layer, geglu=geglu, **blocks)[0]
    return matmul_residual(h, w, x, modulation, layer, **blocks)[0]


def parse_block(text: str) -> tuple[Tiling, bool]:
    """'NxK[t][sS][wW][kP]' -> (the Tiling of NxK[sS][wW][kP], transposed): '32x256' ->
    (Tiling(32, 256), False); '16x512ts4' -> (Tiling(16, 512, num_stages=4), True)."""
    match = re.fullmatch(r"(\d+x\d+)(t?)(.*)", text)
    try:
        return Tiling.parse(match[1] + match[3]), match[2] == "t"
    except (TypeError, ValueError):
        raise SystemExit(f"--blocks: {text!r} is not NxK[t][sS][wW][kP] (e.g. 32x256, 32x256t, 16x512s4k2)") from None


def gpu_us_per_call(fn, args, calls: int) -> float | None:
    """Mean GPU kernel time of one call of fn, microseconds: the durations of the kernels on
    the GPU's streams in a jax.profiler trace of `calls` calls; None without a GPU."""
    if jax.default_backend() != "gpu":
        return None
    trace_dir = tempfile.mkdtemp()
    with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
        for _ in range(calls):
            jax.block_until_ready(fn(*args))
    return sum(e["dur"] for e in gpu_kernel_events(trace_dir)) / calls


def every_layer(layer_fn, layers: int):
    """jit of the product for every layer of the stack (one output per layer)."""
    return jax.jit(lambda *args: tuple(layer_fn(*args, layer) for layer in range(layers)))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=300)
    parser.add_argument("--products", default=",".join(PRODUCTS))
    parser.add_argument("--blocks", default="16x256,32x256,64x256,32x512,16x512s4,32x256t",
                        help="comma-separated NxK[t][sS][wW][kP]: output columns x inner elements per "
                        "program step; t: on the weights stored transposed; S pipeline stages (3), W "
                        "warps (4), P programs splitting the inner dimension (1)")
    parser.add_argument("--layers", type=int, default=LAYERS)
    parser.add_argument("--interpret", action="store_true",
                        help="run the kernels in Pallas's interpreter (a check on the CPU, not a timing)")
    parser.add_argument("--results", help="Markdown file to append the table to")
    args = parser.parse_args(argv)
    products = args.products.split(",")
    if unknown := sorted(set(products) - set(PRODUCTS)):
        raise SystemExit(f"--products: unknown {unknown}; known: {', '.join(PRODUCTS)}")
    blocks = [parse_block(b) for b in args.blocks.split(",")]

    rows = []
    for product in products:
        data = inputs(product, args.layers)
        x, modulation, w, h = data
        weight_bytes = w[0].size * w.dtype.itemsize
        variants = {"xla": (functools.partial(xla_product, product), data)}
        for text, (tiling, transposed) in zip(args.blocks.split(","), blocks):
            layer_fn = functools.partial(
                pallas_product, product, tiling=tiling, transposed=transposed, interpret=args.interpret
            )
            operands = (x, modulation, jnp.swapaxes(w, 1, 2), h) if transposed else data
            variants[f"pallas_{text}"] = (layer_fn, operands)
        last = args.layers - 1
        expected = np.asarray(xla_product(product, *data, last), np.float32)
        base = None
        for name, (layer_fn, operands) in variants.items():
            try:
                got = np.asarray(layer_fn(*operands, last), np.float32)
            except Exception as e:  # a kernel Triton cannot lower: report it, time the rest
                message = f"{type(e).__name__}: {str(e).splitlines()[0][:120]}"
                print(f"{product} {name}: failed, {message}", flush=True)
                rows.append([product, name, "failed", "", "", "", "", message])
                continue
            error = (np.abs(got - expected) / np.maximum(np.abs(expected), 1)).max()
            if error > TOLERANCE:
                raise SystemExit(f"{product} {name}: the last layer is {error:.3g} from xla's (tolerance {TOLERANCE})")
            fn = every_layer(layer_fn, args.layers)
            times = timed(fn, operands, args.repeats)
            median, p95 = statistics.median(times), float(np.percentile(times, 95))
            gpu = gpu_us_per_call(fn, operands, min(args.repeats, 50))
            # The GPU's kernel time where there is one (host time carries ~15 us a layer of dispatch).
            per_layer = (median if gpu is None else gpu) / args.layers
            base = per_layer if base is None else base
            print(f"{product} {name}: median {median:.1f} us, per layer {per_layer:.2f} us", flush=True)
            rows.append([
                product, name, f"{median:.1f}", f"{p95:.1f}", "" if gpu is None else f"{gpu / args.layers:.2f}",
                f"{weight_bytes / per_layer / 1e3:.0f}", f"{per_layer / base:.3f}", f"{error:.1e}",
            ])
    publish(
        f"Cached-call matrix products of the action expert, {args.layers} layers, pi0.5 size, bf16"
        + (" (Pallas interpreter)" if args.interpret else ""),
        f"{provenance()}; {ROWS} rows (batch 1 x 10 tokens); {args.repeats} calls per variant, "
        f"after {min(5, args.repeats)} of warm-up, by the host clock (median, P95: the 18 layers' "
        "call); GPU us per layer: the kernels' time on the GPU's streams in a profiler trace of "
        "up to 50 calls. GB/s and the ratio: of the GPU time per layer (without a GPU, of the host "
        "median's).",
        markdown_table(
            ["product", "variant", "median us:", "P95 us:", "GPU us per layer:", "GB/s:", "ratio to xla:",
             "max rel diff:"],
            rows,
        ),
        args.results,
    )


if __name__ == "__main__":
    main()
