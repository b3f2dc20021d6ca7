"""`ravel-train`: streaming-aligned fine-tuning from a preset (train/presets/).

    ravel-train --preset tiny_cpu --out runs/tiny
    ravel-train --preset tiny_cpu --data demos/intercept_pick --cameras scene=base_0_rgb \
        --out runs/tiny_mjx
    ravel-train --preset pi05_libero_like --data demos/dom --init ckpts/pi05_libero \
        --tokenizer paligemma_tokenizer.model --out runs/libero
    ravel-train --preset pi05_libero_like --lora-rank 32 ...   (LoRA on the action expert)

Writes <out>/metrics.jsonl, <out>/loss.png, <out>/checkpoints/ (resumed from when present) and
<out>/export/ (an openpi-layout inference checkpoint). Multi-host: launch one process per host
with JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES and JAX_PROCESS_ID set (or under SLURM).
"""

from __future__ import annotations

import argparse
import json
import pathlib

import jax

from ravel_jax.training import sharding
from ravel_jax.training.checkpoint import initial_params
from ravel_jax.training.config import TrainConfig
from ravel_jax.training.data import StreamingSampler, dataset_norm_stats, lerobot_episodes
from ravel_jax.training.lora import LoraConfig
from ravel_jax.training.loop import METRICS_FILE, run
from ravel_jax.transforms import PolicyTransforms
from train import presets


def plot_loss(metrics_path: pathlib.Path, png_path: pathlib.Path) -> None:
    """The loss curve of a metrics.jsonl as a PNG (log-scale loss against step)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # A resumed run logs the steps after its checkpoint again (with the same values): keep one.
    rows = {}
    for line in metrics_path.read_text().splitlines():
        if line.strip():
            row = json.loads(line)
            rows[row["step"]] = row["loss"]
    steps = sorted(rows)
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(steps, [rows[s] for s in steps])
    ax.set_xlabel("step")
    ax.set_ylabel("streaming-aligned loss")
    ax.set_yscale("log")
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(png_path, dpi=100)
    plt.close(fig)


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="ravel-train", description=__doc__.splitlines()[0])
    parser.add_argument("--preset", required=True, choices=presets.names())
    parser.add_argument("--out", required=True, type=pathlib.Path, help="run directory")
    parser.add_argument("--init", help="openpi checkpoint to start from (default: the preset's)")
    parser.add_argument(
        "--data", type=pathlib.Path, help="a LeRobot v3.0 dataset (default: the preset's episodes)"
    )
    parser.add_argument(
        "--cameras",
        help="dataset camera to model camera, e.g. scene=base_0_rgb,wrist=left_wrist_0_rgb "
        "(default: the preset's)",
    )
    parser.add_argument("--tokenizer", help="SentencePiece model (default: the preset's)")
    parser.add_argument("--steps", type=int, help="override the preset's number of steps")
    parser.add_argument("--batch-size", type=int, help="override the preset's global batch size")
    parser.add_argument("--fsdp", type=int, help="devices on the mesh's fsdp axis")
    parser.add_argument("--seed", type=int, help="override the preset's seed")
    parser.add_argument(
        "--lora-rank",
        type=int,
        help="train rank-R LoRA adapters (alpha = R) on the action expert's attention and MLP "
        "in place of its weights; 0 trains the full expert (default: the preset's)",
    )
    parser.add_argument(
        "--augment",
        action=argparse.BooleanOptionalAction,
        help="openpi's training image augmentations (default: the preset's)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser.parse_args(argv)


def train_config(args: argparse.Namespace, preset: presets.Preset) -> TrainConfig:
    """The preset's TrainConfig with the command line's overrides."""
    overrides = {
        key: value
        for key, value in {
            "num_steps": args.steps,
            "batch_size": args.batch_size,
            "fsdp_devices": args.fsdp,
            "seed": args.seed,
            "augment": args.augment,
        }.items()
        if value is not None
    }
    if args.lora_rank is not None:
        overrides["lora"] = LoraConfig.of_rank(args.lora_rank) if args.lora_rank > 0 else None
    return preset.config.replace(**overrides)


def main(argv=None) -> None:
    args = parse_args(argv)
    sharding.initialize_distributed()
    preset = presets.load(args.preset)
    config = train_config(args, preset)
    if args.data is None:
        episodes = preset.episodes()
    else:
        cameras = preset.data_cameras
        if args.cameras:
            cameras = dict(pair.split("=", 1) for pair in args.cameras.split(","))
        episodes = lerobot_episodes(args.data, cameras, progress=not args.no_progress)
    norm_stats = dataset_norm_stats(episodes)
    transforms = PolicyTransforms.from_config(
        config.model,
        norm_stats,
        args.tokenizer or preset.tokenizer,
        discrete_state_input=preset.discrete_state_input,
    )
    sampler = StreamingSampler(
        episodes,
        transforms,
        horizon=config.model.action_horizon,
        num_offsets=config.num_offsets,
        max_offset=config.max_offset,
        seed=config.seed,
        process_index=jax.process_index(),
        fop_image_keys=config.model.fop_image_keys,
        relative_dims=config.relative_dims,
    )
    params = initial_params(config.model, args.init or preset.base_checkpoint, seed=config.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    run(
        config,
        sampler,
        params,
        args.out,
        norm_stats=norm_stats,
        asset_id=preset.asset_id,
        progress=not args.no_progress,
    )
    if jax.process_index() == 0:
        plot_loss(args.out / METRICS_FILE, args.out / "loss.png")
        print(f"metrics: {args.out / METRICS_FILE}")
        print(f"loss plot: {args.out / 'loss.png'}")
        print(f"export: {args.out / 'export'}")


if __name__ == "__main__":
    main()
