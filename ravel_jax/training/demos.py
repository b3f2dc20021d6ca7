"""A generated demonstration set for smoke-training on CPU: 2-D reaching toward a target.

Each episode: a point starts at a random position in [-1, 1]^2 and a target sits at another;
the scripted expert commands a velocity toward the target, proportional to the remaining
distance and capped at `max_speed`, so the action depends on the state and on the target,
which is visible only in the image. The camera frame shows the target (red) and the point
(blue) as squares on grey. State: the point's position [2]; action: the commanded velocity [2].
"""

from __future__ import annotations

import numpy as np

from ravel_jax.training.data import Episode

PROMPT = "move the blue point to the red square"


def _square(frame: np.ndarray, xy: np.ndarray, colour, half: int) -> None:
    size = frame.shape[0]
    col, row = ((xy + 1.0) / 2.0 * (size - 1)).round().astype(int)
    frame[max(row - half, 0) : row + half + 1, max(col - half, 0) : col + half + 1] = colour


def reaching_episodes(
    num_episodes: int,
    length: int,
    *,
    image_size: int = 224,
    camera: str = "base_0_rgb",
    gain: float = 0.3,
    max_speed: float = 0.15,
    seed: int = 0,
) -> list[Episode]:
    """`num_episodes` scripted episodes of `length` steps with one camera of image_size^2."""
    rng = np.random.default_rng(seed)
    episodes = []
    half = max(1, image_size // 28)
    for _ in range(num_episodes):
        target = rng.uniform(-0.8, 0.8, 2)
        point = rng.uniform(-0.8, 0.8, 2)
        frames, states, actions = [], [], []
        for _ in range(length):
            velocity = gain * (target - point)
            speed = np.linalg.norm(velocity)
            if speed > max_speed:
                velocity *= max_speed / speed
            frame = np.full((image_size, image_size, 3), 128, np.uint8)
            _square(frame, target, (220, 30, 30), half)
            _square(frame, point, (30, 30, 220), half)
            frames.append(frame)
            states.append(point.copy())
            actions.append(velocity)
            point = point + velocity
        episodes.append(
            Episode(
                images={camera: np.stack(frames)},
                state=np.asarray(states, np.float64),
                actions=np.asarray(actions, np.float64),
                prompt=PROMPT,
            )
        )
    return episodes
