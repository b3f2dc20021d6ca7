"""`ravel-demos` (eval/generate_demos.py over ravel_jax/datasets/demos.py): 2 short expert
episodes of intercept_pick, rendered in JAX, written as LeRobot v3.0 and read back.

One MJX rollout compile (about 40 s on a 2-core CPU) dominates the test's time, so episodes
are 6 ticks at 16x16 and failures are kept (no episode can succeed in 0.24 s).
"""

import numpy as np

from eval.generate_demos import main
from ravel_jax.datasets import LeRobotV3Dataset
from ravel_jax.envs.language import PICK_VERBS
from ravel_jax.envs.scene import FINGER_OPEN, RETRACT_POS

TICKS = 6
SIZE = 16


def test_generate_demos_writes_what_the_env_shows(tmp_path, capsys):
    root = tmp_path / "demos"
    main([str(root), "--tasks", "intercept_pick/train", "--episodes", "2", "--length",
          str(TICKS), "--size", str(SIZE), "--seed", "3", "--keep-failures"])
    assert "wrote 2 episodes of 1 task(s)" in capsys.readouterr().out
    dataset = LeRobotV3Dataset(root)
    assert (dataset.num_episodes, dataset.num_frames, dataset.fps) == (2, 2 * TICKS, 25)
    assert dataset.cameras == ("scene", "wrist")
    assert (dataset.state_size, dataset.action_size) == (5, 5)

    for i in range(2):
        episode = dataset.episode(i)
        assert episode["state"].shape == episode["action"].shape == (TICKS, 5)
        # the gripper starts at the retract pose with open fingers, then follows the expert
        np.testing.assert_allclose(episode["state"][0, :3], RETRACT_POS, atol=1e-6)
        np.testing.assert_allclose(episode["state"][0, 4], 2 * FINGER_OPEN, atol=1e-6)
        assert np.abs(np.diff(episode["state"][:, :3], axis=0)).max() > 1e-4
        assert episode["task"].split(" the ")[0] in PICK_VERBS, episode["task"]
        for camera in ("scene", "wrist"):
            frames = episode["images"][camera]
            assert frames.shape == (TICKS, SIZE, SIZE, 3) and frames.dtype == np.uint8
            assert frames.std() > 5.0  # a rendered scene, not a blank image
        assert not np.array_equal(episode["images"]["scene"], episode["images"]["wrist"])
    assert len(dataset.tasks) == len(set(dataset.tasks)) >= 1
    stats = dataset.stats["observation.state"]
    assert np.all(stats["q01"] <= stats["q99"]) and np.array_equal(stats["count"], [2 * TICKS])
