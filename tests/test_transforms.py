"""Tests of ravel_jax/transforms.py: the openpi pipeline reproduces the fixture's model inputs."""

import dataclasses

import numpy as np
import pytest

from ravel_jax.config import IMAGE_KEYS, fixture_config
from ravel_jax.errors import NormStatsError, ObservationError
from ravel_jax.normalize import NormStatsSet, load_norm_stats
from ravel_jax.transforms import PolicyTransforms, libero_inputs, parse_delta_action_mask


@pytest.fixture(scope="module")
def stats(fixture_dir):
    return load_norm_stats(fixture_dir / "checkpoint" / "assets" / "fixture_droid_like")


@pytest.fixture(scope="module")
def transforms(fixture_dir, stats) -> PolicyTransforms:
    return PolicyTransforms.from_config(
        fixture_config(), stats, fixture_dir / "tokenizer" / "standin_spm.model"
    )


def raw_example(reference, i: int) -> dict:
    return {
        "image": {key: reference[f"image_{key}"][i] for key in IMAGE_KEYS},
        "image_mask": {key: reference[f"image_mask_{key}"][i] for key in IMAGE_KEYS},
        "state": reference["raw_state"][i],
        "prompt": str(reference["prompt"][i]),
    }


def test_from_config_picks_openpi_choices(transforms, fixture_dir, stats):
    assert transforms.use_quantiles and transforms.discrete_state_input
    assert (transforms.action_dim, transforms.robot_action_dim, transforms.tokenizer.max_len) == (
        32,
        8,
        48,
    )
    pi0 = PolicyTransforms.from_config(
        fixture_config(pi05=False), stats, fixture_dir / "tokenizer" / "standin_spm.model"
    )
    assert not pi0.use_quantiles and not pi0.discrete_state_input


def test_pipeline_reproduces_reference_inputs(transforms, reference):
    obs = transforms.observation([raw_example(reference, 0), raw_example(reference, 1)])
    np.testing.assert_array_equal(np.asarray(obs.tokenized_prompt), reference["tokenized_prompt"])
    np.testing.assert_array_equal(
        np.asarray(obs.tokenized_prompt_mask), reference["tokenized_prompt_mask"]
    )
    np.testing.assert_allclose(np.asarray(obs.state), reference["state"], rtol=0, atol=1e-6)
    for key in IMAGE_KEYS:
        np.testing.assert_array_equal(np.asarray(obs.images[key]), reference[f"image_{key}"])
        np.testing.assert_array_equal(
            np.asarray(obs.image_masks[key]), reference[f"image_mask_{key}"]
        )
    single = transforms.observation(raw_example(reference, 1))
    assert single.batch_size == 1
    np.testing.assert_array_equal(
        np.asarray(single.tokenized_prompt[0]), reference["tokenized_prompt"][1]
    )


def test_training_actions_and_output_round_trip(transforms, reference):
    actions = transforms.actions_in(reference["raw_actions"])
    assert actions.dtype == np.float32 and actions.shape == (2, 10, 32)
    np.testing.assert_allclose(actions, reference["actions"], rtol=0, atol=1e-6)
    robot = transforms.actions_out(reference["actions"])
    assert robot.shape == (2, 10, 8)
    np.testing.assert_allclose(robot, reference["raw_actions"], rtol=0, atol=1e-6)


def test_non_224_uint8_frames_are_resized_with_pad(transforms, reference):
    raw = raw_example(reference, 0)
    raw["image"]["base_0_rgb"] = np.full((121, 200, 3), 255, dtype=np.uint8)
    base = np.asarray(transforms.observation(raw).images["base_0_rgb"][0])
    assert base.shape == (224, 224, 3)
    assert (base[:44] == -1.0).all() and (base[44:179] == 1.0).all() and (base[179:] == -1.0).all()


def test_pi05_libero_format_without_state(fixture_dir, stats, reference):
    libero = PolicyTransforms.from_config(
        fixture_config(),
        stats,
        fixture_dir / "tokenizer" / "standin_spm.model",
        discrete_state_input=False,
        robot_action_dim=7,
    )
    frame = np.full((256, 256, 3), 0.5, dtype=np.float32)
    raw = libero_inputs(
        {
            "observation/image": frame,
            "observation/wrist_image": np.transpose(frame, (2, 0, 1)),
            "observation/state": reference["raw_state"][0],
            "prompt": "pick up the red cube",
        }
    )
    obs = libero.observation(raw)
    ids, mask = libero.tokenizer.tokenize("pick up the red cube")
    np.testing.assert_array_equal(np.asarray(obs.tokenized_prompt[0]), ids)
    np.testing.assert_array_equal(np.asarray(obs.tokenized_prompt_mask[0]), mask)
    assert [bool(obs.image_masks[k][0]) for k in IMAGE_KEYS] == [True, True, False]
    # 0.5 -> uint8 127 -> 127 / 255 * 2 - 1; 256 x 256 is resized to 224 x 224 without bars.
    np.testing.assert_allclose(
        np.asarray(obs.images["left_wrist_0_rgb"]), 127 / 255 * 2 - 1, atol=1e-6
    )
    assert float(obs.images["right_wrist_0_rgb"].max()) == -1.0
    assert libero.actions_out(np.zeros((10, 32))).shape == (10, 7)


def test_errors_name_the_problem(transforms, reference):
    raw = raw_example(reference, 0)
    del raw["image"]["right_wrist_0_rgb"]
    with pytest.raises(ObservationError, match="missing camera 'right_wrist_0_rgb'"):
        transforms.observation(raw)
    with pytest.raises(ObservationError, match="raw observation has no 'prompt'"):
        transforms.observation(
            {k: v for k, v in raw_example(reference, 0).items() if k != "prompt"}
        )
    wide = raw_example(reference, 0) | {"state": np.zeros(40)}
    with pytest.raises(ObservationError, match=r"at most action_dim=32 dims, found shape \[40\]"):
        transforms.observation(wide)
    only_actions = PolicyTransforms(
        norm_stats=NormStatsSet(
            {"actions": transforms.norm_stats["actions"]}, source="robot/norm_stats.json"
        ),
        tokenizer=transforms.tokenizer,
        image_keys=IMAGE_KEYS,
        action_dim=32,
        robot_action_dim=8,
        use_quantiles=True,
        discrete_state_input=True,
    )
    with pytest.raises(NormStatsError, match=r"robot/norm_stats.json: no norm stats for 'state'"):
        only_actions.observation(raw_example(reference, 0))
    with pytest.raises(ObservationError, match=r"last dim action_dim=32, found shape \[10, 8\]"):
        transforms.actions_out(np.zeros((10, 8)))


def test_delta_action_mask_notation_is_openpis():
    aloha = parse_delta_action_mask("6,-1,6,-1")
    assert aloha == (True,) * 6 + (False,) + (True,) * 6 + (False,)
    assert parse_delta_action_mask("-2, 3") == (False, False, True, True, True)
    with pytest.raises(ValueError, match="'x' is not a signed count"):
        parse_delta_action_mask("6,x")
    with pytest.raises(ValueError, match="counts must be non-zero"):
        parse_delta_action_mask("6,0")


def test_delta_actions_come_back_absolute_against_the_raw_state(transforms, reference):
    """openpi's AbsoluteActions: unnormalise, then + raw state on the mask's dims."""
    delta = dataclasses.replace(transforms, delta_action_mask=parse_delta_action_mask("3,-1,2"))
    raw_state = reference["raw_state"]  # [2, 8]
    got = delta.actions_out(reference["actions"], raw_state)
    plain = transforms.actions_out(reference["actions"])
    mask = np.array([1, 1, 1, 0, 1, 1, 0, 0], np.float64)
    np.testing.assert_array_equal(got, plain + (mask * raw_state)[:, None, :])
    assert np.abs(raw_state[:, :3]).min() > 0  # the check is not vacuous
    with pytest.raises(ValueError, match="delta actions need the raw state"):
        delta.actions_out(reference["actions"])
    with pytest.raises(ObservationError, match=r"raw_state: expected leading shape \[2\], found \[8\]"):
        delta.actions_out(reference["actions"], raw_state[0])
    with pytest.raises(ValueError, match="delta_action_mask has 9 entries but the state has 8 dims"):
        dataclasses.replace(transforms, delta_action_mask=(True,) * 9)


def test_training_targets_refuse_delta_actions(transforms, reference):
    """actions_in builds absolute targets only: with a delta mask it must not train targets that
    actions_out would shift by the state."""
    delta = dataclasses.replace(transforms, delta_action_mask=parse_delta_action_mask("3,-1,2"))
    with pytest.raises(ValueError, match=r"actions_in: .*delta actions \(delta_action_mask\)"):
        delta.actions_in(reference["raw_actions"])
