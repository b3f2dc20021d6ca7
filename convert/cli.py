"""`ravel-convert`: openpi JAX checkpoints <-> PyTorch safetensors (openpi's and LeRobot's layouts).

    ravel-convert to-pytorch CKPT OUT [--lerobot] [--dtype float32|bfloat16] [--overwrite]
                             [--keep-extra] [--action-horizon N] [--max-token-len N]
    ravel-convert to-openpi SAFETENSORS_DIR OUT [--dtype ...] [--overwrite] [--keep-extra]
    ravel-convert inspect PATH

The conversion itself lives in `ravel_jax.checkpoints.pytorch`; this program parses arguments,
reports and turns the library's errors into one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import sys
import time

from ravel_jax.checkpoints import pytorch
from ravel_jax.errors import RavelError

DTYPES = ("bfloat16", "float32")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ravel-convert", description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)

    def common(sub: argparse.ArgumentParser) -> None:
        sub.add_argument("--dtype", choices=DTYPES, help="cast every tensor (default: as stored)")
        sub.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
        sub.add_argument(
            "--keep-extra",
            action="store_true",
            help="carry parameters that are neither openpi's nor RAVEL's (default: an error)",
        )
        sub.add_argument("--quiet", action="store_true", help="no progress bar")

    to_pt = commands.add_parser("to-pytorch", help="openpi checkpoint -> model.safetensors + config.json")
    to_pt.add_argument("ckpt", help="openpi checkpoint directory (holds params/ and assets/)")
    to_pt.add_argument("out", help="output directory (created)")
    to_pt.add_argument("--lerobot", action="store_true", help="LeRobot PI05Policy names (model. prefix) and config.json")
    to_pt.add_argument("--action-horizon", type=int, help="recorded in config.json (default 50)")
    to_pt.add_argument("--max-token-len", type=int, help="recorded in config.json (default 200 pi0.5, 48 pi0)")
    common(to_pt)

    def heads(sub: argparse.ArgumentParser) -> None:
        sub.add_argument(
            "--head-dim",
            type=int,
            help="Gemma head_dim, for files that record neither ravel_config nor a paligemma_variant",
        )
        sub.add_argument("--vision-heads", type=int, help="SigLIP head count (with --head-dim)")

    to_jax = commands.add_parser("to-openpi", help="model.safetensors (openpi or LeRobot) -> openpi checkpoint")
    to_jax.add_argument("source", help="directory holding model.safetensors (and config.json), or the file")
    to_jax.add_argument("out", help="output checkpoint directory (created; params/ and assets/)")
    common(to_jax)
    heads(to_jax)

    show = commands.add_parser("inspect", help="print the inferred configuration and parameter count")
    show.add_argument("path", help="openpi checkpoint, its params/ directory, or a PyTorch checkpoint")
    heads(show)
    return parser


def _heads(args: argparse.Namespace, parser: argparse.ArgumentParser) -> pytorch.HeadLayout | None:
    given = (args.head_dim, args.vision_heads)
    if given == (None, None):
        return None
    if None in given:
        parser.error("--head-dim and --vision-heads go together")
    return pytorch.HeadLayout(args.head_dim, args.vision_heads, "--head-dim / --vision-heads")


def _describe(report: pytorch.Inspection) -> str:
    config = report.config
    lines = [
        f"path:        {report.path}",
        f"format:      {report.format}",
        f"model:       {'pi0.5' if config.pi05 else 'pi0'}",
        f"parameters:  {report.num_params:,} ({report.num_tensors} stored tensors; dtypes {', '.join(report.dtypes)})",
    ]
    for name, gemma in (("vlm", config.vlm), ("expert", config.expert)):
        lines.append(
            f"{name + ':':<12} width {gemma.width}, depth {gemma.depth}, mlp {gemma.mlp_dim}, "
            f"heads {gemma.num_heads}, kv heads {gemma.num_kv_heads}, head_dim {gemma.head_dim}"
        )
    vision = config.vision
    lines += [
        f"vision:      width {vision.width}, depth {vision.depth}, mlp {vision.mlp_dim}, heads "
        f"{vision.num_heads}, patch {vision.patch_size}, image {vision.image_size}",
        f"vocab:       {config.vocab_size}",
        f"action_dim:  {config.action_dim}",
        f"horizon:     {config.action_horizon}, max_token_len {config.max_token_len}",
        f"extensions:  {', '.join(report.extensions) if report.extensions else 'none'}",
    ]
    record = report.training_record
    if record is None:
        lines.append("trained:     no ravel.json (horizon and prompt length are defaults)")
    else:
        relative = "none" if record.relative_dims is None else "".join(
            "R" if dim else "." for dim in record.relative_dims
        )
        lines.append(
            f"trained:     ravel.json: slots of {record.actions_per_slot} actions, state in "
            f"prompt {record.discrete_state_input}, relative dims {relative}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    start = time.perf_counter()
    try:
        if args.command == "inspect":
            print(_describe(pytorch.inspect_checkpoint(args.path, _heads(args, parser))))
            return 0
        options = dict(
            dtype=args.dtype, keep_extra=args.keep_extra, overwrite=args.overwrite, progress=not args.quiet
        )
        if args.command == "to-pytorch":
            fields = {
                key: value
                for key, value in (("action_horizon", args.action_horizon), ("max_token_len", args.max_token_len))
                if value is not None
            }
            out = pytorch.export_checkpoint(args.ckpt, args.out, lerobot=args.lerobot, **options, **fields)
        else:
            out = pytorch.import_checkpoint(args.source, args.out, heads=_heads(args, parser), **options)
    except RavelError as error:
        print(f"ravel-convert: error: {error}", file=sys.stderr)
        return 2
    print(f"wrote {out} in {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
