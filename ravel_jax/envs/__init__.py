"""MJX dynamic-object environments: scenes, motion, tasks, cameras and scripted experts.

    env = make("intercept_pick", "train")          # or any name in TASKS ("family/split")
    state = jax.jit(env.reset)(jax.random.key(0))
    state = jax.jit(env.step)(state, action)       # action [5]: x, y, z, yaw, grip
    expert = Expert(env); batch_rollout(env, expert, rngs, length)
"""

from ravel_jax.envs.env import DynamicObjectEnv, State, make
from ravel_jax.envs.expert import Expert, ExpertState
from ravel_jax.envs.language import instruction
from ravel_jax.envs.render import CameraConfig
from ravel_jax.envs.rollout import Trajectory, batch_rollout, expert_rollout
from ravel_jax.envs.tasks import FAMILIES, SPLITS, TASKS, TaskSpec, make_task

__all__ = [
    "CameraConfig", "DynamicObjectEnv", "Expert", "ExpertState", "FAMILIES", "SPLITS", "State",
    "TASKS", "TaskSpec", "Trajectory", "batch_rollout", "expert_rollout", "instruction", "make",
    "make_task",
]
