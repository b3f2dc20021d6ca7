"""The checkpoint arguments shared by the programs that load a policy (`ravel-sample`, `ravel-serve`)."""

from __future__ import annotations

import argparse


def add_policy_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", nargs="?", help="openpi checkpoint dir (default: bundled)")
    parser.add_argument("--tokenizer", help="SentencePiece model (default: the bundled stand-in)")
    parser.add_argument("--asset-id")
    parser.add_argument("--dtype", choices=["bfloat16", "float32"], default="bfloat16")
    parser.add_argument("--action-horizon", type=int)
    parser.add_argument("--max-token-len", type=int)
    parser.add_argument(
        "--delta-action-mask", type=_delta_action_mask,
        help="openpi's make_bool_mask counts of the dims trained as deltas, e.g. 6,-1,6,-1 for ALOHA",
    )
    parser.add_argument(
        "--absent-cameras", type=_camera_list, default=(),
        help="comma-separated cameras of the checkpoint this robot never has (pi05_droid: "
        "right_wrist_0_rgb), left out of the prefix; requests must send them masked or not at all",
    )


def _camera_list(spec: str) -> tuple[str, ...]:
    from ravel_jax.policy import parse_camera_list

    return parse_camera_list(spec)


def _delta_action_mask(spec: str) -> tuple[bool, ...]:
    from ravel_jax.transforms import parse_delta_action_mask

    try:
        return parse_delta_action_mask(spec)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def load_policy_from_args(args: argparse.Namespace, **kwargs):
    """`ravel_jax.load_policy` with the arguments `add_policy_arguments` defined."""
    from ravel_jax.policy import load_policy

    return load_policy(
        args.checkpoint,
        tokenizer=args.tokenizer,
        asset_id=args.asset_id,
        dtype=args.dtype,
        action_horizon=args.action_horizon,
        max_token_len=args.max_token_len,
        delta_action_mask=args.delta_action_mask,
        absent_cameras=args.absent_cameras,
        **kwargs,
    )
