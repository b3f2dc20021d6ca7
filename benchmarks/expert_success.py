"""Scripted-expert success rate per task family: seeded episodes, state-only envs.

    python benchmarks/expert_success.py --episodes 100 --split test
    python benchmarks/expert_success.py --families intercept_pick catch_place --json out.json

Seeds are jax.random.split(key(seed), episodes); each episode runs to the family's timeout.
Prints one line per family (success rate, mean expert resets) and optionally writes JSON.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import numpy as np
from tqdm import tqdm

from ravel_jax.envs import FAMILIES, Expert, batch_rollout, make


def success_rate(family: str, split: str, episodes: int, seed: int) -> dict:
    """Run `episodes` expert episodes of family/split; returns success and reset statistics."""
    env = make(family, split, None)
    rngs = jax.random.split(jax.random.key(seed), episodes)
    t0 = time.perf_counter()
    state, memory, _ = batch_rollout(env, Expert(env), rngs, env.task.timeout)
    success = np.asarray(state.metrics["success"])
    return {
        "family": family, "split": split, "episodes": episodes,
        "success": float(success.mean()),
        "failure": float(np.asarray(state.metrics["failure"]).mean()),
        "mean_resets": float(np.asarray(memory.resets).mean()),
        "seconds": time.perf_counter() - t0,
    }


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--families", nargs="+", default=list(FAMILIES))
    p.add_argument("--split", default="test")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", help="write the per-family results here")
    args = p.parse_args()
    results = []
    for family in tqdm(args.families, desc="families"):
        r = success_rate(family, args.split, args.episodes, args.seed)
        results.append(r)
        tqdm.write(f"{family:18s} {args.split}: success {r['success']:.2f} failure "
                   f"{r['failure']:.2f} resets {r['mean_resets']:.2f} ({r['seconds']:.0f} s)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
