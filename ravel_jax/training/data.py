"""Training batches from demonstration episodes: sampling (t_o, p), targets with padding masks,
openpi preprocessing, and a background prefetcher.

Episodes come in memory as `Episode`s (frames, states, actions and prompt of one demonstration);
`lerobot_episodes` reads them from a LeRobot v3.0 dataset (`ravel_jax.datasets`). Row t of an
episode holds the observation at control step t and the action commanded after it (LeRobot's
layout).

A batch is a pure function of (seed, batch index, process index): resuming at step s draws
exactly the batches an uninterrupted run draws from step s on, so the data position to save is
the step itself.

Per example: t_o uniform over all frames of all episodes; P offsets p uniform in
[0, min(max_offset, T - 1 - t_o)] (t_a = t_o + p stays inside the episode); targets are rows
t_a .. t_a + H - 1, normalised and padded to the model's action dim (`PolicyTransforms.actions_in`);
rows past the episode's end repeat its last action, as LeRobot does, and are masked False. With
`relative_dims` (paper appendix A) the targets' relative dims are taken against the state at t_a,
in normalised coordinates: target - state, both normalised and padded to the action dim, which is
what `ravel_jax.rolling` feeds the model at that control step (`RollingConfig.relative_dims`).
For a model with FOP (`fop_image_keys` given) each offset also carries the observation at t_a (the
FOP cameras' frames and the normalised state), as the Fast Observation Pathway sees it at
deployment.
"""

from __future__ import annotations

import dataclasses
import queue
import threading
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import numpy as np
from tqdm import tqdm

from ravel_jax.datasets.reader import LeRobotV3Dataset
from ravel_jax.errors import DatasetError
from ravel_jax.image_tools import normalize_image
from ravel_jax.models.fop import FopObservation
from ravel_jax.normalize import NormStats, compute_norm_stats, normalize, pad_to_dim
from ravel_jax.observation import Observation
from ravel_jax.training.objective import StreamingBatch
from ravel_jax.transforms import PolicyTransforms


@dataclasses.dataclass(frozen=True)
class Episode:
    """One demonstration of T steps.

    images: camera key (the model's, e.g. "base_0_rgb") -> [T, h, w, 3] uint8 frames; cameras
      the model reads but the episode lacks enter as black frames with image mask False.
    state: [T, d_s] raw robot state. actions: [T, d_a] raw actions. prompt: the task text.
    """

    images: Mapping[str, np.ndarray]
    state: np.ndarray
    actions: np.ndarray
    prompt: str

    def __post_init__(self):
        length = len(self.state)
        if length < 1 or len(self.actions) != length:
            raise DatasetError(
                f"episode {self.prompt!r}: {length} states and {len(self.actions)} actions; "
                "need the same number, at least one"
            )
        for key, frames in self.images.items():
            if frames.shape[0] != length or frames.ndim != 4 or frames.dtype != np.uint8:
                raise DatasetError(
                    f"episode {self.prompt!r}: camera {key!r} has frames {frames.shape} "
                    f"{frames.dtype}; expected [{length}, h, w, 3] uint8"
                )

    @property
    def length(self) -> int:
        return len(self.state)


def lerobot_episodes(root, cameras: Mapping[str, str], *, progress: bool = True) -> list[Episode]:
    """Every episode of the LeRobot v3.0 dataset at `root`, decoded into memory.

    cameras: dataset camera name (without "observation.images.") -> the model's camera key,
    e.g. {"scene": "base_0_rgb", "wrist": "left_wrist_0_rgb"}; other dataset cameras are
    dropped. The prompt is the episode's task.
    """
    dataset = LeRobotV3Dataset(root)
    unknown = sorted(set(cameras) - set(dataset.cameras))
    if unknown:
        raise DatasetError(f"{root}: no camera {unknown}; the dataset has {list(dataset.cameras)}")
    episodes = []
    for i in tqdm(range(dataset.num_episodes), desc="reading episodes", disable=not progress):
        raw = dataset.episode(i)
        episodes.append(
            Episode(
                images={model_key: raw["images"][name] for name, model_key in cameras.items()},
                state=raw["state"],
                actions=raw["action"],
                prompt=raw["task"],
            )
        )
    return episodes


def dataset_norm_stats(episodes: Sequence[Episode]) -> dict[str, NormStats]:
    """openpi's norm stats of "state" and "actions" over every row of every episode."""
    return {
        "state": compute_norm_stats([e.state for e in episodes]),
        "actions": compute_norm_stats([e.actions for e in episodes]),
    }


class StreamingSampler:
    """Builds host-side `StreamingBatch`es (numpy leaves) from episodes.

    horizon: H = K * h target rows per offset. num_offsets: P. max_offset: the largest p.
    fop_image_keys: the FOP cameras (`Pi0Config.fop_image_keys`); empty for a model without FOP.
    relative_dims: per action dim, True where targets are relative to the state at t_a (padded
    with False up to the action dim); None for absolute targets.
    """

    def __init__(
        self,
        episodes: Sequence[Episode],
        transforms: PolicyTransforms,
        *,
        horizon: int,
        num_offsets: int,
        max_offset: int,
        seed: int = 0,
        process_index: int = 0,
        fop_image_keys: Sequence[str] = (),
        relative_dims: Sequence[bool] | None = None,
    ):
        if not episodes:
            raise DatasetError("no episodes to train on")
        if num_offsets < 1 or max_offset < 0:
            raise ValueError(
                f"num_offsets must be >= 1 and max_offset >= 0, got {num_offsets}, {max_offset}"
            )
        self.episodes = list(episodes)
        self.transforms = transforms
        self.horizon = horizon
        self.num_offsets = num_offsets
        self.max_offset = max_offset
        self.seed = seed
        self.process_index = process_index
        self.fop_image_keys = tuple(fop_image_keys)
        missing = [
            (e.prompt, key)
            for e in self.episodes
            for key in self.fop_image_keys
            if key not in e.images
        ]
        if missing:
            raise DatasetError(f"FOP cameras missing from episodes (prompt, camera): {missing[:5]}")
        self._ends = np.cumsum([e.length for e in self.episodes])
        self.relative = None
        if relative_dims is not None:
            dims = list(relative_dims)
            if len(dims) > transforms.action_dim:
                raise ValueError(
                    f"relative_dims has {len(dims)} entries but action_dim is "
                    f"{transforms.action_dim}"
                )
            self.relative = np.asarray(dims + [False] * (transforms.action_dim - len(dims)))

    @property
    def num_frames(self) -> int:
        return int(self._ends[-1])

    def example(self, episode: Episode, t_o: int, offsets: np.ndarray) -> dict[str, Any]:
        """One example: openpi's model dict of the observation at t_o, plus "actions"
        [P, H, A] (relative dims against the state at t_a), "action_mask" [P, H], "offsets" [P]
        and, with FOP, "fop_images" {camera: [P, h, w, 3] uint8} and "fop_state" [P, A] at each
        t_a."""
        rows = t_o + offsets[:, None] + np.arange(self.horizon)[None, :]
        mask = rows < episode.length
        targets = episode.actions[np.minimum(rows, episode.length - 1)]
        reference = next(iter(episode.images.values()))[t_o] if episode.images else None
        images, image_mask = {}, {}
        for key in self.transforms.image_keys:
            if key in episode.images:
                images[key] = episode.images[key][t_o]
            elif reference is None:
                raise DatasetError(f"episode {episode.prompt!r} has no camera frames")
            else:
                images[key] = np.zeros_like(reference)
                image_mask[key] = False
        model_dict = self.transforms.example(
            {
                "image": images,
                "image_mask": image_mask,
                "state": episode.state[t_o],
                "prompt": episode.prompt,
            }
        )
        t_a = t_o + offsets
        actions = self.transforms.actions_in(targets)
        if self.relative is not None:
            current = self.state_at(episode, t_a)[:, None, :]
            actions = np.where(self.relative, actions - current, actions)
        model_dict["actions"] = actions
        model_dict["action_mask"] = mask
        model_dict["offsets"] = offsets.astype(np.int32)
        if self.fop_image_keys:
            model_dict["fop_images"] = {
                key: episode.images[key][t_a] for key in self.fop_image_keys
            }
            model_dict["fop_state"] = self.state_at(episode, t_a)
        return model_dict

    def state_at(self, episode: Episode, steps: np.ndarray) -> np.ndarray:
        """[len(steps), A] float32: the episode's state at `steps`, normalised and padded."""
        state = normalize(
            episode.state[steps],
            self.transforms.norm_stats["state"],
            use_quantiles=self.transforms.use_quantiles,
        )
        return pad_to_dim(state, self.transforms.action_dim).astype(np.float32)

    def batch(self, index: int, batch_size: int) -> StreamingBatch:
        """Batch number `index` of this process, `batch_size` rows, numpy leaves."""
        rng = np.random.default_rng([self.seed, index, self.process_index])
        frames = rng.integers(0, self.num_frames, batch_size)
        examples = []
        for frame in frames:
            e = int(np.searchsorted(self._ends, frame, side="right"))
            episode = self.episodes[e]
            t_o = int(frame - (self._ends[e] - episode.length))
            limit = min(self.max_offset, episode.length - 1 - t_o)
            offsets = rng.integers(0, limit + 1, self.num_offsets)
            examples.append(self.example(episode, t_o, offsets))
        return collate(examples, self.transforms.image_keys)


def collate(examples: Sequence[Mapping[str, Any]], image_keys: Sequence[str]) -> StreamingBatch:
    """Stacks examples from `StreamingSampler.example` into a numpy `StreamingBatch`."""

    def stack(name):
        return np.stack([e[name] for e in examples])

    images = {
        key: normalize_image(np.stack([e["image"][key] for e in examples])) for key in image_keys
    }
    masks = {
        key: np.asarray([bool(e["image_mask"].get(key, True)) for e in examples])
        for key in image_keys
    }
    obs = Observation(
        images=images,
        image_masks=masks,
        state=stack("state").astype(np.float32),
        tokenized_prompt=stack("tokenized_prompt").astype(np.int32),
        tokenized_prompt_mask=stack("tokenized_prompt_mask"),
    )
    fop_obs = None
    if "fop_images" in examples[0]:
        fop_obs = FopObservation(
            images={
                key: normalize_image(np.stack([e["fop_images"][key] for e in examples]))
                for key in examples[0]["fop_images"]
            },
            state=stack("fop_state"),
        )
    return StreamingBatch(
        obs=obs,
        actions=stack("actions").astype(np.float32),
        action_mask=stack("action_mask"),
        offsets=stack("offsets"),
        fop_obs=fop_obs,
    )


class Prefetcher:
    """Makes `make(index)` for index = start, start + 1, ... in a background thread, `depth`
    ahead, so the host prepares the next batches while the accelerator runs the current one.

    Iterating yields (index, batch). An exception in the thread is re-raised by the iterator.
    `close()` stops the thread.
    """

    def __init__(self, make: Callable[[int], Any], start: int, depth: int = 2):
        self._make = make
        self._queue: queue.Queue = queue.Queue(maxsize=max(1, depth))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(start,), daemon=True)
        self._thread.start()

    def _run(self, index: int) -> None:
        while not self._stop.is_set():
            try:
                item = (index, self._make(index), None)
            except BaseException as error:  # handed to the consumer, who re-raises it
                item = (index, None, error)
            while not self._stop.is_set():
                try:
                    self._queue.put(item, timeout=0.1)
                    break
                except queue.Full:
                    continue
            if item[2] is not None:
                return
            index += 1

    def __iter__(self) -> Iterator[tuple[int, Any]]:
        while True:
            index, batch, error = self._queue.get()
            if error is not None:
                raise error
            yield index, batch

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
