"""`ravel-sample`: load a checkpoint (the bundled fixture-size one by default) and sample actions.

Prints the robot actions of one observation and the time taken (load, first call with compile,
median of warm calls).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from eval.policy_args import add_policy_arguments, load_policy_from_args


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="ravel-sample", description=__doc__.splitlines()[0])
    add_policy_arguments(parser)
    parser.add_argument("--prompt", default="pick up the red cube")
    parser.add_argument("--steps", type=int, default=10, help="Euler steps")
    parser.add_argument("--repeats", type=int, default=5, help="warm calls to time")
    args = parser.parse_args(argv)


    start = time.perf_counter()
    policy = load_policy_from_args(args, num_steps=args.steps)
    load_s = time.perf_counter() - start
    config = policy.model.config
    rng = np.random.default_rng(0)
    state_dim = policy.transforms.norm_stats["state"].dim
    raw = {
        "image": {
            key: rng.integers(0, 256, (240, 320, 3), dtype=np.uint8) for key in config.image_keys
        },
        "state": rng.uniform(-1, 1, state_dim),
        "prompt": args.prompt,
    }
    start = time.perf_counter()
    result = policy.infer(raw)
    first_ms = (time.perf_counter() - start) * 1e3
    warm = [policy.infer(raw)["policy_timing"]["infer_ms"] for _ in range(args.repeats)]

    np.set_printoptions(precision=4, suppress=True, linewidth=120)
    print(f"model: {config.kind}, {sum(v.size for v in _leaves(policy)):,} parameters, {args.dtype}")
    print(f"actions [{result['actions'].shape[0]} x {result['actions'].shape[1]}]:")
    print(result["actions"])
    print(
        f"load {load_s:.2f} s | first infer (with compile) {first_ms:.0f} ms | "
        f"warm infer median {statistics.median(warm):.1f} ms over {len(warm)} calls"
    )


def _leaves(policy):
    import jax
    from flax import nnx

    return jax.tree.leaves(nnx.state(policy.model, nnx.Param))


if __name__ == "__main__":
    main()
