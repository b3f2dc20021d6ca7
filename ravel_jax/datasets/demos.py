"""Scripted-expert demonstrations of registered env tasks, as episodes for `write_dataset`.

Each batch of seeds runs `batch_rollout` (reset, then `length` ticks of expert act + env step,
one jitted vmap per task and batch size). Tick t of a rollout becomes frame t while the episode
is not yet done (ticks after done repeat the frozen final state and are dropped):
    state   float32 [T, 5]   obs["state"]: grasp point xyz, gripper yaw, finger opening (m)
    action  float32 [T, 5]   the expert's label action (absolute x, y, z, yaw, grip target),
                             not the executed one, which carries the execution noise
    images  {"scene", "wrist": uint8 [T, H, W, 3]}  the in-JAX cameras (envs/render.py)
    task    str              the episode's language instruction (envs/language.py)
"""

from __future__ import annotations

from collections.abc import Iterator

import jax
import numpy as np

from ravel_jax.envs import CameraConfig, Expert, batch_rollout, instruction, make
from ravel_jax.errors import DatasetError

CAMERAS = {"images/scene": "scene", "images/wrist": "wrist"}


def expert_episodes(family: str, split: str, num_episodes: int, *, cameras: CameraConfig,
                    length: int | None = None, batch_size: int = 16, seed: int = 0,
                    successes_only: bool = True, max_batches: int | None = None
                    ) -> Iterator[dict]:
    """Yield `num_episodes` expert episodes of task `family/split` (dicts as in the docstring).

    `length` is the number of ticks rolled out (default: the task's timeout). With
    `successes_only`, failed episodes are skipped and more seeds are drawn; DatasetError after
    `max_batches` batches (default 4 * ceil(num_episodes / batch_size)) without enough of them.
    Seeds: batch k uses `jax.random.split(fold_in(key(seed), k), batch_size)`.
    """
    env = make(family, split, cameras)
    expert = Expert(env)
    length = env.task.timeout if length is None else length
    batches = -(-num_episodes // batch_size)
    max_batches = 4 * batches if max_batches is None else max_batches
    written = 0
    for k in range(max_batches):
        rngs = jax.random.split(jax.random.fold_in(jax.random.key(seed), k), batch_size)
        state, _, trajectory = batch_rollout(env, expert, rngs, length)
        done = np.asarray(trajectory.done)
        success = np.asarray(state.metrics["success"]) > 0
        states = np.asarray(trajectory.obs["state"], np.float32)
        labels = np.asarray(trajectory.label, np.float32)
        images = {name: np.asarray(trajectory.obs[key]) for key, name in CAMERAS.items()}
        for b in range(batch_size):
            if successes_only and not success[b]:
                continue
            ticks = int(np.argmax(done[b])) if done[b].any() else length
            episode = jax.tree.map(lambda x, b=b: x[b], state.info["episode"])
            yield {
                "state": states[b, :ticks], "action": labels[b, :ticks],
                "images": {name: frames[b, :ticks] for name, frames in images.items()},
                "task": instruction(env.task, episode),
            }
            written += 1
            if written == num_episodes:
                return
    raise DatasetError(f"{family}/{split}: only {written} of {num_episodes} expert episodes "
                       f"{'succeeded ' if successes_only else ''}in {max_batches} batches of "
                       f"{batch_size} x {length} ticks")
