"""`ravel.json` (ravel_jax/checkpoints/training_record.py): what an export records of its
training run, how `load_policy` and the policy server honour it, and the errors of a bad one."""

import json
import shutil

import numpy as np
import pytest
from websockets.sync.client import connect

from ravel_jax.checkpoints.training_record import (
    TrainingRecord,
    parse_training_record,
    read_training_record,
    write_training_record,
)
from ravel_jax.errors import CheckpointError
from ravel_jax.policy import Policy, bundled_checkpoint, load_policy
from ravel_jax.serving import policy_server
from ravel_jax.serving.msgpack_numpy import unpackb

RELATIVE = (True, False, True)
RECORD = TrainingRecord(
    action_horizon=10, max_token_len=48, discrete_state_input=False, actions_per_slot=2,
    relative_dims=RELATIVE,
)


@pytest.fixture(scope="module")
def recorded_checkpoint(tmp_path_factory):
    """The bundled checkpoint with a ravel.json of a relative-action model in slots of 2."""
    ckpt = tmp_path_factory.mktemp("recorded") / "ckpt"
    shutil.copytree(bundled_checkpoint(), ckpt)
    write_training_record(ckpt, RECORD)
    return ckpt


def load(ckpt, **kwargs):
    return load_policy(ckpt, tokenizer=bundled_checkpoint() / "tokenizer.model", dtype="float32", **kwargs)


def test_record_round_trips_through_its_file(tmp_path):
    path = write_training_record(tmp_path, RECORD)
    assert json.loads(path.read_text())["relative_dims"] == [True, False, True]
    assert read_training_record(tmp_path) == RECORD
    absolute = TrainingRecord(50, 200, True)
    write_training_record(tmp_path, absolute)
    assert read_training_record(tmp_path) == absolute
    assert json.loads(path.read_text())["relative_dims"] is None


def test_an_openpi_checkpoint_has_no_record():
    assert read_training_record(bundled_checkpoint()) is None


GOOD = {"action_horizon": 10, "max_token_len": 48, "discrete_state_input": False}


@pytest.mark.parametrize(
    "change, message",
    [
        ({"num_steps": 3}, r"unknown keys \['num_steps'\]"),
        ({"action_horizon": None}, r"missing keys \['action_horizon'\]"),
        ({"action_horizon": 10.0}, "action_horizon must be int, found 10.0"),
        ({"action_horizon": True}, "action_horizon must be int, found True"),
        ({"discrete_state_input": 0}, "discrete_state_input must be bool, found 0"),
        ({"actions_per_slot": 0}, "actions_per_slot must be >= 1, found 0"),
        ({"actions_per_slot": 3}, "actions_per_slot 3 does not divide action_horizon 10"),
        ({"relative_dims": [1, 0]}, "relative_dims must be null or a list of booleans"),
        ({"relative_dims": "all"}, "relative_dims must be null or a list of booleans"),
    ],
)
def test_a_bad_record_is_named(change, message):
    record = {**GOOD, **change}
    record = {key: value for key, value in record.items() if value is not None}
    with pytest.raises(CheckpointError, match=f"my/ravel.json: {message}"):
        parse_training_record(record, "my/ravel.json")


def test_unparsable_file_is_named(tmp_path):
    (tmp_path / "ravel.json").write_text("{not json")
    with pytest.raises(CheckpointError, match=r"ravel.json: unreadable"):
        read_training_record(tmp_path)
    (tmp_path / "ravel.json").write_text("[1, 2]")
    with pytest.raises(CheckpointError, match="expected a JSON object, found list"):
        read_training_record(tmp_path)


def test_load_policy_takes_the_record(recorded_checkpoint):
    policy = load(recorded_checkpoint)
    assert policy.relative_dims == RELATIVE
    assert policy.actions_per_slot == 2
    assert policy.model.config.action_horizon == 10
    assert policy.transforms.tokenizer.max_len == 48
    assert policy.transforms.discrete_state_input is False
    # Arguments that agree with the record are fine.
    assert load(recorded_checkpoint, action_horizon=10, discrete_state_input=False).relative_dims == RELATIVE


@pytest.mark.parametrize(
    "argument, message",
    [
        ({"action_horizon": 15}, "action_horizon=15 contradicts .*ravel.json, which records 10"),
        ({"max_token_len": 200}, "max_token_len=200 contradicts .*ravel.json, which records 48"),
        ({"discrete_state_input": True}, "discrete_state_input=True contradicts .*records False"),
    ],
)
def test_load_policy_refuses_arguments_against_the_record(recorded_checkpoint, argument, message):
    with pytest.raises(CheckpointError, match=message):
        load(recorded_checkpoint, **argument)


def test_relative_dims_longer_than_the_action_is_refused(tmp_path):
    ckpt = tmp_path / "ckpt"
    shutil.copytree(bundled_checkpoint(), ckpt)
    write_training_record(ckpt, TrainingRecord(10, 48, False, relative_dims=(True,) * 33))
    with pytest.raises(CheckpointError, match="relative_dims has 33 entries but the model's action_dim is 32"):
        load(ckpt)


def test_infer_returns_absolute_actions_of_a_relative_model(recorded_checkpoint):
    relative = load(recorded_checkpoint)
    absolute = Policy(relative.model, relative.transforms)
    rng = np.random.default_rng(0)
    config = relative.model.config
    raw = {
        "image": {k: rng.integers(0, 256, (224, 224, 3), dtype=np.uint8) for k in config.image_keys},
        "state": rng.uniform(-1, 1, 8),
        "prompt": "pick up the red cube",
    }
    noise = rng.standard_normal((config.action_horizon, config.action_dim))
    base = absolute.infer(raw, noise=noise)["actions"]
    got = relative.infer(raw, noise=noise)["actions"]
    # The model's relative dims plus the normalised state, unnormalised (an affine map per dim).
    state = np.asarray(relative.transforms.observation(raw).state)[0]
    mask = np.zeros(config.action_dim)
    mask[: len(RELATIVE)] = RELATIVE
    out = relative.transforms.actions_out
    shift = out(np.broadcast_to(mask * state, base.shape[:1] + (config.action_dim,))) - out(
        np.zeros((base.shape[0], config.action_dim))
    )
    np.testing.assert_allclose(got, base + shift, rtol=0, atol=1e-4)
    assert np.abs(shift[:, 0]).min() > 1e-2 and np.all(shift[:, 1] == 0)


def test_rolling_server_serves_the_recorded_slots_and_dims(recorded_checkpoint):
    policy = load(recorded_checkpoint)
    server = policy_server(policy, "rolling", warmup=False).start()
    try:
        with connect(f"ws://127.0.0.1:{server.port}", max_size=None) as ws:
            metadata = unpackb(ws.recv())
    finally:
        server.close()
    assert metadata["actions_per_reply"] == 2
    assert metadata["num_slots"] == 5
    assert metadata["relative_dims"] == list(RELATIVE)
    with pytest.raises(ValueError, match="actions_per_slot=1: the policy was trained with slots of 2"):
        policy_server(policy, "rolling", actions_per_slot=1, warmup=False)
