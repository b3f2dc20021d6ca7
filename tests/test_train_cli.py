"""`ravel-train` (train/cli.py): the tiny preset trains on generated demos on CPU and its loss
falls; it writes metrics JSONL, a loss plot and an openpi-layout export."""

import json

from ravel_jax.training.lora import LoraConfig
from train import cli, presets


def test_presets_are_valid():
    assert presets.names() == ["pi05_libero_like", "tiny_cpu"]
    libero = presets.load("pi05_libero_like").config
    assert libero.model.expert.width == 1024 and libero.model.vlm.width == 2048
    assert libero.objective.num_slots * libero.objective.actions_per_slot == 10
    assert libero.batch_size == 128 and libero.num_steps == 5000
    assert libero.augment and libero.lora is None and not presets.load("tiny_cpu").config.augment


def test_lora_and_augment_flags_override_the_preset():
    preset = presets.load("pi05_libero_like")

    def config(*flags):
        return cli.train_config(cli.parse_args(["--preset", "pi05_libero_like", "--out", "x", *flags]), preset)

    assert config() == preset.config
    lora = config("--lora-rank", "16", "--no-augment")
    assert lora.lora == LoraConfig(16, 16, 16.0, 16.0) and not lora.augment
    assert config("--lora-rank", "0").lora is None


def test_tiny_preset_loss_falls(tmp_path):
    out = tmp_path / "run"
    cli.main(["--preset", "tiny_cpu", "--out", str(out), "--steps", "30", "--batch-size", "4", "--no-progress"])
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [5, 10, 15, 20, 25, 30]
    first, last = rows[0]["loss"], rows[-1]["loss"]
    assert last < 0.6 * first, [r["loss"] for r in rows]
    assert all(0 < r["valid_fraction"] <= 1 and r["grad_norm"] > 0 for r in rows)
    png = (out / "loss.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000
    assert (out / "export" / "params").is_dir()
    assert (out / "export" / "assets" / "reaching" / "norm_stats.json").is_file()
