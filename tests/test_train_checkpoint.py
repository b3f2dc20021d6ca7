"""Train-state checkpoints (ravel_jax/training/checkpoint.py, loop.py): a run killed with SIGKILL
and resumed ends with exactly the parameters of an uninterrupted run; the export is an openpi
checkpoint of the final weights with its training record."""

import os
import signal
import subprocess
import sys

import numpy as np

WORKER = r"""
import os, signal, sys
import numpy as np
from flax import traverse_util
from ravel_jax.config import fixture_config
from ravel_jax.policy import bundled_checkpoint
from ravel_jax.training.checkpoint import TrainCheckpointer, initial_params
from ravel_jax.training.config import TrainConfig
from ravel_jax.training.data import StreamingSampler, dataset_norm_stats
from ravel_jax.training.demos import reaching_episodes
from ravel_jax.training.loop import run
from ravel_jax.training.objective import ObjectiveConfig
from ravel_jax.training.optimizer import OptimizerConfig
from ravel_jax.transforms import PolicyTransforms

out, kill_at = sys.argv[1], int(sys.argv[2])
model = fixture_config(offset_conditioning=True, dtype="float32", image_keys=("base_0_rgb",))
config = TrainConfig(
    name="kill", model=model, objective=ObjectiveConfig(5, 2),
    optimizer=OptimizerConfig(peak_lr=1e-3, warmup_steps=1, decay_steps=20),
    num_steps=6, batch_size=2, num_offsets=2, max_offset=4, ema_decay=0.9, save_every=2, keep=2, log_every=1,
)
episodes = reaching_episodes(3, 12, seed=1)
stats = dataset_norm_stats(episodes)
transforms = PolicyTransforms.from_config(model, stats, bundled_checkpoint() / "tokenizer.model", discrete_state_input=False)
sampler = StreamingSampler(episodes, transforms, horizon=10, num_offsets=2, max_offset=4, seed=3)
print("LATEST", TrainCheckpointer(os.path.join(out, "checkpoints"), save_every=2).latest_step(), flush=True)

def on_step(step, metrics):
    if step == kill_at:
        os.kill(os.getpid(), signal.SIGKILL)

state = run(config, sampler, initial_params(model, bundled_checkpoint()), out, norm_stats=stats, asset_id="reaching", on_step=on_step, progress=False)
flat = traverse_util.flatten_dict(state.params(use_ema=True), sep="/")
np.savez(os.path.join(out, "final.npz"), step=int(state.step), **{k: np.asarray(v, np.float32) for k, v in flat.items()})
"""


def _run(out, kill_at):
    # The three runs share the suite's compilation cache (conftest.py): one compile of the step.
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    return subprocess.run(
        [sys.executable, "-c", WORKER, str(out), str(kill_at)], env=env, capture_output=True, text=True, timeout=300
    )


def _latest(proc) -> str:
    return next(l for l in proc.stdout.splitlines() if l.startswith("LATEST")).split()[1]


def test_sigkilled_run_resumes_to_the_uninterrupted_parameters(tmp_path):
    straight = _run(tmp_path / "straight", -1)
    assert straight.returncode == 0, straight.stderr[-3000:]
    killed = _run(tmp_path / "killed", 5)
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-3000:]
    assert not (tmp_path / "killed" / "final.npz").exists()
    resumed = _run(tmp_path / "killed", -1)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert _latest(resumed) in ("2", "4")  # it resumed from a checkpoint of the killed run
    a = np.load(tmp_path / "straight" / "final.npz")
    b = np.load(tmp_path / "killed" / "final.npz")
    assert int(a["step"]) == int(b["step"]) == 6
    assert sorted(a.files) == sorted(b.files)
    for key in a.files:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    # keep-last-2 of saves every 2 steps: steps 4 and 6 remain.
    kept = sorted(int(p.name) for p in (tmp_path / "straight" / "checkpoints").iterdir() if p.name.isdigit())
    assert kept == [4, 6]

    from ravel_jax.checkpoints.openpi import read_checkpoint

    _, exported, assets = read_checkpoint(tmp_path / "straight" / "export")
    assert list(assets) == ["reaching"]
    kernel = np.asarray(exported["action_out_proj"]["kernel"], np.float32)
    np.testing.assert_array_equal(kernel, a["action_out_proj/kernel"])
    assert np.abs(a["offset_mlp_out/kernel"]).max() > 0  # the zero-initialised layer trained

    from ravel_jax.checkpoints.training_record import TrainingRecord, read_training_record

    # What serving needs and the weights cannot say: H = 10, the fixture's 48 tokens, no state
    # in the prompt, slots of h = 2 (ObjectiveConfig(5, 2)), absolute actions.
    assert read_training_record(tmp_path / "straight" / "export") == TrainingRecord(10, 48, False, 2, None)
