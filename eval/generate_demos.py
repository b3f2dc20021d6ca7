"""`ravel-demos`: scripted-expert demonstrations of chosen env tasks, written as a LeRobot v3.0
dataset (observation.state [5], action [5], cameras observation.images.scene / .wrist).

    ravel-demos OUT --tasks intercept_pick catch_place/visual_ood --episodes 100 --size 64

A task is a family (split "train") or "family/split" from ravel_jax.envs.TASKS. Each task gets
--episodes episodes, successful ones only unless --keep-failures. Prints one summary line.
"""

from __future__ import annotations

import argparse
import itertools
import time


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="ravel-demos", description=__doc__.splitlines()[0])
    parser.add_argument("out", help="dataset root to create")
    parser.add_argument("--tasks", nargs="+", required=True, help="family or family/split")
    parser.add_argument("--episodes", type=int, default=100, help="episodes per task")
    parser.add_argument("--length", type=int, help="ticks rolled out (default: task timeout)")
    parser.add_argument("--size", type=int, default=64, help="camera height and width (pixels)")
    parser.add_argument("--batch-size", type=int, default=16, help="episodes per jitted rollout")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--keep-failures", action="store_true",
                        help="also write episodes the expert failed")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing OUT")
    args = parser.parse_args(argv)

    from ravel_jax.datasets import write_dataset
    from ravel_jax.datasets.demos import expert_episodes
    from ravel_jax.envs import CameraConfig, make

    cameras = CameraConfig(args.size, args.size)
    tasks = [task.split("/", 1) if "/" in task else (task, "train") for task in args.tasks]
    streams = [
        expert_episodes(family, split, args.episodes, cameras=cameras, length=args.length,
                        batch_size=min(args.batch_size, args.episodes), seed=args.seed,
                        successes_only=not args.keep_failures)
        for family, split in tasks
    ]
    fps = round(1.0 / make(*tasks[0], cameras).dt)
    start = time.perf_counter()
    root = write_dataset(args.out, itertools.chain.from_iterable(streams), fps=fps,
                         robot_type="ravel_mjx_gripper", overwrite=args.overwrite,
                         total=args.episodes * len(tasks))
    print(f"wrote {args.episodes * len(tasks)} episodes of {len(tasks)} task(s) to {root} "
          f"in {time.perf_counter() - start:.1f} s")


if __name__ == "__main__":
    main()
