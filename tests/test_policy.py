"""The public API end to end: checkpoint dir + raw observation dicts -> openpi's actions."""

import argparse
import pathlib

import jax
import numpy as np
import pytest

import ravel_jax
from ravel_jax import policy as policy_module
from ravel_jax.errors import CheckpointError, ObservationError
from ravel_jax.ready import spin_until_ready


def fixture_policy(fixture_dir, **options):
    """openpi's fixture checkpoint in float32, at the reference's horizon and prompt length."""
    return ravel_jax.load_policy(
        fixture_dir / "checkpoint",
        tokenizer=fixture_dir / "tokenizer" / "standin_spm.model",
        dtype="float32",
        action_horizon=10,
        max_token_len=48,
        **options,
    )


@pytest.fixture(scope="module")
def policy_f32(fixture_dir):
    return fixture_policy(fixture_dir)


def raw_examples(reference, config):
    return [
        {
            "image": {k: reference[f"image_{k}"][i] for k in config.image_keys},
            "image_mask": {k: bool(reference[f"image_mask_{k}"][i]) for k in config.image_keys},
            "state": reference["raw_state"][i],
            "prompt": str(reference["prompt"][i]),
        }
        for i in range(2)
    ]


def test_raw_dicts_give_openpis_actions(policy_f32, reference):
    config = policy_f32.model.config
    result = policy_f32.infer(raw_examples(reference, config), noise=reference["sample_noise"])
    expected = policy_f32.transforms.actions_out(reference["f32_actions_10steps"])
    assert result["actions"].shape == (2, 10, 8)
    # Unnormalising scales by (q99 - q01) / 2, so compare at that scale.
    scale = np.max((policy_f32.transforms.norm_stats["actions"].q99 - policy_f32.transforms.norm_stats["actions"].q01) / 2)
    np.testing.assert_allclose(result["actions"], expected, rtol=0, atol=1e-4 * scale)
    assert result["policy_timing"]["infer_ms"] > 0


def test_single_example_is_unbatched(policy_f32, reference):
    raw = raw_examples(reference, policy_f32.model.config)[0]
    result = policy_f32.infer(raw, noise=reference["sample_noise"][0])
    assert result["actions"].shape == (10, 8)


def test_infer_polls_the_sampled_chunk_ready(policy_f32, reference, monkeypatch):
    polled = []

    def recording_spin(tree):
        polled.append(tree)
        return spin_until_ready(tree)

    monkeypatch.setattr(policy_module, "spin_until_ready", recording_spin)
    raw = raw_examples(reference, policy_f32.model.config)[0]
    result = policy_f32.infer(raw, noise=reference["sample_noise"][0])
    assert len(polled) == 1 and isinstance(polled[0], jax.Array) and polled[0].shape[1:] == (10, 32)
    assert result["actions"].shape == (10, 8)


def test_missing_camera_is_named(policy_f32, reference):
    raw = raw_examples(reference, policy_f32.model.config)[0]
    del raw["image"]["left_wrist_0_rgb"]
    with pytest.raises(ObservationError, match="left_wrist_0_rgb"):
        policy_f32.infer(raw)


def test_wrong_image_shape_is_named(policy_f32, reference):
    raw = raw_examples(reference, policy_f32.model.config)[0]
    raw["image"]["base_0_rgb"] = np.zeros((224, 224), np.uint8)
    with pytest.raises(ObservationError, match=r"base_0_rgb.*\[224, 224\]"):
        policy_f32.infer(raw)


def test_wrong_noise_shape(policy_f32, reference):
    raw = raw_examples(reference, policy_f32.model.config)[0]
    with pytest.raises(ObservationError, match="noise: expected"):
        policy_f32.infer(raw, noise=np.zeros((5, 32)))


def test_unknown_asset_id(fixture_dir):
    with pytest.raises(CheckpointError, match="no asset 'libero'"):
        ravel_jax.load_policy(
            fixture_dir / "checkpoint",
            tokenizer=fixture_dir / "tokenizer" / "standin_spm.model",
            asset_id="libero",
        )


def test_missing_params_dir(tmp_path, fixture_dir):
    with pytest.raises(CheckpointError, match="no params/"):
        ravel_jax.load_policy(tmp_path, tokenizer=fixture_dir / "tokenizer" / "standin_spm.model")


def test_bundled_checkpoint_is_the_fixture(fixture_dir):
    bundled = ravel_jax.bundled_checkpoint()
    for name in ("params/manifest.ocdbt", "assets/fixture_droid_like/norm_stats.json"):
        assert (bundled / name).read_bytes() == (fixture_dir / "checkpoint" / name).read_bytes()
    assert (bundled / "tokenizer.model").read_bytes() == (fixture_dir / "tokenizer" / "standin_spm.model").read_bytes()


def test_delta_action_checkpoint_returns_absolute_actions(policy_f32, fixture_dir, reference):
    """An openpi delta-action config (ALOHA-style mask): infer adds each example's raw state."""
    delta = fixture_policy(fixture_dir, delta_action_mask=(True,) * 6 + (False,))
    raw = raw_examples(reference, policy_f32.model.config)
    plain = policy_f32.infer(raw, noise=reference["sample_noise"])["actions"]
    got = delta.infer(raw, noise=reference["sample_noise"])["actions"]
    mask = np.array([1] * 6 + [0, 0], np.float64)
    np.testing.assert_allclose(got, plain + (mask * reference["raw_state"])[:, None, :], rtol=0, atol=1e-9)
    single = delta.infer(raw[1], noise=reference["sample_noise"][1])["actions"]
    np.testing.assert_allclose(single, got[1], rtol=0, atol=1e-5)

    from ravel_jax.serving import policy_server

    with pytest.raises(ValueError, match="rolling mode cannot serve openpi delta actions"):
        policy_server(delta, "rolling", warmup=False)


@pytest.fixture(scope="module")
def policy_two_cameras(fixture_dir):
    return fixture_policy(fixture_dir, absent_cameras=("right_wrist_0_rgb",))


def test_an_absent_camera_gives_openpis_actions_for_it_masked(policy_two_cameras, policy_f32, reference):
    """openpi's example 1 has its right wrist camera masked: leaving it out of the prefix gives
    the same actions, from a prefix 256 tokens shorter."""
    config = policy_two_cameras.model.config
    assert config.image_keys == ("base_0_rgb", "left_wrist_0_rgb")
    assert config.prefix_len == len(reference["prefix_input_mask"][1]) - config.vision.num_patches
    raw = raw_examples(reference, policy_f32.model.config)[1]  # all three cameras
    assert raw["image_mask"]["right_wrist_0_rgb"] is False
    result = policy_two_cameras.infer(raw, noise=reference["sample_noise"][1])
    expected = policy_two_cameras.transforms.actions_out(reference["f32_actions_10steps"][1])
    stats = policy_two_cameras.transforms.norm_stats["actions"]
    np.testing.assert_allclose(result["actions"], expected, rtol=0, atol=1e-4 * np.max((stats.q99 - stats.q01) / 2))
    # sent without the camera at all, the same
    del raw["image"]["right_wrist_0_rgb"], raw["image_mask"]["right_wrist_0_rgb"]
    again = policy_two_cameras.infer(raw, noise=reference["sample_noise"][1])
    np.testing.assert_array_equal(again["actions"], result["actions"])


def test_an_absent_camera_sent_unmasked_is_refused(policy_two_cameras, policy_f32, reference):
    raw = raw_examples(reference, policy_f32.model.config)[0]  # its right wrist is unmasked
    with pytest.raises(ObservationError, match="'right_wrist_0_rgb' is declared absent.*image_mask True"):
        policy_two_cameras.infer(raw)
    del raw["image_mask"]["right_wrist_0_rgb"]
    with pytest.raises(ObservationError, match="'right_wrist_0_rgb' is declared absent.*no image_mask"):
        policy_two_cameras.infer(raw)


@pytest.mark.parametrize(
    ("absent", "message"),
    [
        (("wrist",), r"absent_cameras \['wrist'\] are not among the checkpoint's cameras"),
        (("base_0_rgb", "base_0_rgb"), "names a camera twice"),
        (("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"), "leaves none of the checkpoint's cameras"),
    ],
)
def test_absent_cameras_must_be_some_of_the_checkpoints(fixture_dir, absent, message):
    with pytest.raises(ValueError, match=message):
        ravel_jax.load_policy(
            fixture_dir / "checkpoint", tokenizer=fixture_dir / "tokenizer" / "standin_spm.model",
            absent_cameras=absent,
        )


def test_a_relative_checkpoint_path_loads(fixture_dir, monkeypatch):
    """orbax reads an OCDBT checkpoint only from an absolute path; a relative one must work too."""
    monkeypatch.chdir(fixture_dir.parent)
    policy = ravel_jax.load_policy(
        pathlib.Path(fixture_dir.name) / "checkpoint",
        tokenizer=pathlib.Path(fixture_dir.name) / "tokenizer" / "standin_spm.model",
    )
    assert policy.model.config.image_keys == ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")


def test_the_cli_passes_absent_cameras_to_the_policy():
    from eval.policy_args import add_policy_arguments, load_policy_from_args

    parser = argparse.ArgumentParser()
    add_policy_arguments(parser)
    args = parser.parse_args(["--absent-cameras", "right_wrist_0_rgb,left_wrist_0_rgb"])
    assert args.absent_cameras == ("right_wrist_0_rgb", "left_wrist_0_rgb")
    policy = load_policy_from_args(args)  # the bundled checkpoint
    assert policy.model.config.image_keys == ("base_0_rgb",)
    assert policy.transforms.absent_cameras == ("right_wrist_0_rgb", "left_wrist_0_rgb")
