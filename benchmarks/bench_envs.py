"""Environment throughput: control steps per second with both 64x64 cameras, at N envs.

Each measurement jits `vmap(scan(env.step))` over N envs and T ticks (constant hover action),
runs it once to compile, then times `--repeats` calls. Reports env control steps/s
(N * T / seconds) of the full step (physics + both cameras) at every N, and at the largest N
also physics only (no cameras) and cameras only (render of the reset states), so the cost can
be attributed.

    python benchmarks/bench_envs.py --n 1 64 1024 4096 --task intercept_pick
    python benchmarks/bench_envs.py --results benchmarks/RESULTS.md   # adds a dated table
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
from report import markdown_table, provenance, publish
from tqdm import tqdm

from ravel_jax.envs import CameraConfig, make
from ravel_jax.envs.render import render_cameras

HOVER = jnp.array([0.0, -0.1, 0.15, 0.0, 1.0])


def _time(fn, args, repeats: int) -> tuple[float, float]:
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return compile_s, best


def measure(task: str, n: int, ticks: int, size: int, repeats: int, breakdown: bool) -> dict:
    """Steps/s of full steps (and, with `breakdown`, physics-only and camera-only) at `n` envs."""
    full_env = make(task, "train", CameraConfig(size, size))
    physics_env = make(task, "train", None)
    rngs = jax.random.split(jax.random.key(0), n)
    states = jax.jit(jax.vmap(physics_env.reset))(rngs)
    full_states = jax.jit(jax.vmap(full_env.reset))(rngs)

    def rollout(env):
        def run(s):
            return jax.lax.scan(lambda c, _: (env.step(c, HOVER), None), s, None, length=ticks)[0]
        return jax.jit(jax.vmap(run))

    def render_all(s):
        def many(_, __):
            return None, render_cameras(full_env._render_scene, full_env.cameras, s.data,
                                        s.info["episode"])
        return jax.lax.scan(many, None, None, length=ticks)[1]

    row = {"n": n, "physics": float("nan"), "cameras": float("nan")}
    variants = [("full", rollout(full_env), full_states)]
    if breakdown:
        variants += [("physics", rollout(physics_env), states),
                     ("cameras", jax.jit(jax.vmap(render_all)), full_states)]
    for name, fn, arg in variants:
        compile_s, best = _time(fn, (arg,), repeats)
        row[name] = n * ticks / best
        row[f"{name}_compile_s"] = compile_s
    return row


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="intercept_pick")
    p.add_argument("--n", type=int, nargs="+", default=[1, 64, 1024, 4096])
    p.add_argument("--ticks", type=int, default=10)
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--results", help="Markdown file to append the results table to")
    args = p.parse_args()
    rows = []
    for n in tqdm(args.n, desc="env counts"):
        rows.append(measure(args.task, n, args.ticks, args.size, args.repeats, n == max(args.n)))
        tqdm.write(str(rows[-1]))
    device = jax.devices()[0]
    publish(
        f"Env throughput, {args.task}, 2 cameras {args.size}x{args.size}",
        f"{provenance(card=f'{device.platform}: {device.device_kind}')}; {args.ticks} ticks per call, "
        f"best of {args.repeats}.",
        markdown_table(
            ["N envs:", "full steps/s:", "physics-only steps/s:", "cameras-only frames/s (2 cams):", "compile s (full):"],
            [
                [r["n"], f"{r['full']:,.0f}", f"{r['physics']:,.0f}", f"{r['cameras']:,.0f}", f"{r['full_compile_s']:.0f}"]
                for r in rows
            ],
        ),
        args.results,
    )

if __name__ == "__main__":
    main()
