"""`ravel-sample`: load a checkpoint (the bundled fixture-size one by default) and sample actions.

Prints the robot actions of one observation and the time taken (load, first call with compile,
median of warm calls).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="ravel-sample", description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", nargs="?", help="openpi checkpoint dir (default: bundled)")
    parser.add_argument("--tokenizer", help="SentencePiece model (default: the bundled stand-in)")
    parser.add_argument("--asset-id")
    parser.add_argument("--dtype", choices=["bfloat16", "float32"], default="bfloat16")
    parser.add_argument("--action-horizon", type=int)
    parser.add_argument("--max-token-len", type=int)
    parser.add_argument("--prompt", default="pick up the red cube")
    parser.add_argument("--steps", type=int, default=10, help="Euler steps")
    parser.add_argument("--repeats", type=int, default=5, help="warm calls to time")
    args = parser.parse_args(argv)

    from ravel_jax.policy import load_policy

    start = time.perf_counter()
    policy = load_policy(
        args.checkpoint,
        tokenizer=args.tokenizer,
        asset_id=args.asset_id,
        dtype=args.dtype,
        action_horizon=args.action_horizon,
        max_token_len=args.max_token_len,
        num_steps=args.steps,
    )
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
