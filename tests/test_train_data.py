"""Training batches (ravel_jax/training/data.py): targets from t_a on, padding masks at episode
ends without wrapping into the next episode, the background prefetcher, and episodes read back
from a LeRobot v3.0 dataset."""

import numpy as np
import pytest

from ravel_jax.config import fixture_config
from ravel_jax.datasets import write_dataset
from ravel_jax.errors import DatasetError
from ravel_jax.normalize import unnormalize
from ravel_jax.policy import bundled_checkpoint
from ravel_jax.training.data import (
    Episode,
    Prefetcher,
    StreamingSampler,
    dataset_norm_stats,
    lerobot_episodes,
)
from ravel_jax.training.demos import reaching_episodes
from ravel_jax.transforms import PolicyTransforms

H, P = 10, 3


def _episodes():
    """Actions that name their row: action[t] = (t, episode number)."""
    rng = np.random.default_rng(0)
    episodes = []
    for e, length in enumerate((7, 25, 13)):
        rows = np.arange(length, dtype=np.float64)
        episodes.append(
            Episode(
                images={"base_0_rgb": rng.integers(0, 255, (length, 16, 16, 3), dtype=np.uint8)},
                state=np.stack([rows, np.full(length, e)], axis=1),
                actions=np.stack([rows, np.full(length, float(e))], axis=1),
                prompt=f"task {e}",
            )
        )
    return episodes


@pytest.fixture(scope="module")
def sampler():
    episodes = _episodes()
    config = fixture_config(image_keys=("base_0_rgb",))
    transforms = PolicyTransforms.from_config(
        config, dataset_norm_stats(episodes), bundled_checkpoint() / "tokenizer.model", discrete_state_input=False
    )
    return StreamingSampler(episodes, transforms, horizon=H, num_offsets=P, max_offset=6, seed=1)


def _raw(sampler, actions):
    return unnormalize(actions[..., :2], sampler.transforms.norm_stats["actions"], use_quantiles=True)


def test_example_targets_start_at_t_a_and_mask_the_episode_end(sampler):
    episode = sampler.episodes[2]  # 13 steps
    example = sampler.example(episode, 5, np.asarray([0, 2, 6]))
    raw = _raw(sampler, example["actions"])
    assert example["actions"].shape == (P, H, 32)
    for j, p in enumerate((0, 2, 6)):
        rows = 5 + p + np.arange(H)
        np.testing.assert_array_equal(example["action_mask"][j], rows < 13)
        # Valid rows are rows t_a.. of this episode; padded ones repeat its last action.
        np.testing.assert_allclose(raw[j, :, 0], np.minimum(rows, 12), atol=1e-6)
        np.testing.assert_allclose(raw[j, :, 1], 2.0, atol=1e-6)
    assert example["action_mask"][2].sum() == 2  # t_a = 11: rows 11 and 12 only
    np.testing.assert_array_equal(example["offsets"], [0, 2, 6])


def test_relative_targets_are_absolute_ones_minus_the_state_at_t_a(sampler):
    relative = StreamingSampler(
        sampler.episodes, sampler.transforms, horizon=H, num_offsets=P, max_offset=6, seed=1,
        relative_dims=(True, False),
    )
    episode, offsets = sampler.episodes[1], np.asarray([0, 3, 6])
    absolute = sampler.example(episode, 4, offsets)["actions"]
    got = relative.example(episode, 4, offsets)["actions"]
    # The state at t_a = 4 + p, normalised and padded: rolling.py's model coordinates.
    state = relative.state_at(episode, 4 + offsets)
    assert np.ptp(state[:, 0]) > 0.1  # the state moves between the offsets' t_a
    np.testing.assert_array_equal(got[..., 0], absolute[..., 0] - state[:, None, 0])
    np.testing.assert_array_equal(got[..., 1:], absolute[..., 1:])
    batch, reference = relative.batch(2, 8), sampler.batch(2, 8)
    assert not np.array_equal(batch.actions[..., 0], reference.actions[..., 0])
    np.testing.assert_array_equal(batch.actions[..., 1:], reference.actions[..., 1:])
    with pytest.raises(ValueError, match="relative_dims has 33 entries"):
        StreamingSampler(
            sampler.episodes, sampler.transforms, horizon=H, num_offsets=P, max_offset=6,
            relative_dims=(True,) * 33,
        )


def test_batches_never_wrap_and_are_a_function_of_the_index(sampler):
    batch = sampler.batch(7, 64)
    raw = _raw(sampler, batch.actions)
    mask = batch.action_mask
    assert batch.obs.images["base_0_rgb"].shape == (64, 224, 224, 3)  # resized with pad
    assert mask[:, :, 0].all()  # t_a always inside the episode
    assert (batch.offsets >= 0).all() and (batch.offsets <= 6).all()
    assert len(np.unique(batch.offsets)) == 7
    for b in range(64):
        for j in range(P):
            valid = raw[b, j][mask[b, j]]
            assert np.ptp(valid[:, 1]) < 1e-6  # one episode
            np.testing.assert_allclose(np.diff(valid[:, 0]), 1.0, atol=1e-5)  # consecutive rows
        # Offsets of one example share t_o: t_a - p is the same for all of them.
        t_o = raw[b, :, 0, 0] - batch.offsets[b]
        np.testing.assert_allclose(t_o, t_o[0], atol=1e-5)
    again = sampler.batch(7, 64)
    np.testing.assert_array_equal(again.actions, batch.actions)
    assert not np.array_equal(sampler.batch(8, 64).actions, batch.actions)


def test_prefetcher_yields_in_order_and_reraises():
    prefetcher = Prefetcher(lambda i: i * i, start=3, depth=2)
    got = []
    for index, value in prefetcher:
        got.append((index, value))
        if len(got) == 4:
            break
    prefetcher.close()
    assert got == [(3, 9), (4, 16), (5, 25), (6, 36)]

    def failing(i):
        if i == 2:
            raise DatasetError("frame 2 is unreadable")
        return i

    prefetcher = Prefetcher(failing, start=0)
    with pytest.raises(DatasetError, match="frame 2"):
        for _ in prefetcher:
            pass
    prefetcher.close()


def test_lerobot_dataset_round_trip(tmp_path):
    episodes = reaching_episodes(2, 6, image_size=32, seed=4)
    root = write_dataset(
        tmp_path / "reaching",
        [
            {"state": e.state.astype(np.float32), "action": e.actions.astype(np.float32),
             "images": {"scene": e.images["base_0_rgb"]}, "task": e.prompt}
            for e in episodes
        ],
        fps=10,
        progress=False,
    )
    read = lerobot_episodes(root, {"scene": "base_0_rgb"}, progress=False)
    assert len(read) == 2
    for original, back in zip(episodes, read):
        np.testing.assert_array_equal(back.images["base_0_rgb"], original.images["base_0_rgb"])
        np.testing.assert_allclose(back.actions, original.actions, rtol=1e-6)
        assert back.prompt == original.prompt
    with pytest.raises(DatasetError, match="no camera"):
        lerobot_episodes(root, {"wrist": "left_wrist_0_rgb"}, progress=False)
