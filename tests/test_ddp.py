"""``trainer=ddp``: meta-training in 2 CPU processes (gloo) with 2 episodes each matches one
process with 4 episodes a step (DDP averages the gradients of the ranks' meta-batches)."""

import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
COMMON = [
    "model=reptile_cnn3d",
    "model.inner_steps=1",
    "model.eval_inner_steps=1",
    "debug=fast",
    "data.videos_per_task=3",
    "+data.dataset_overrides.unseen_videos_per_task=3",
    "callbacks.progress_bar=null",
    "+print_config=false",
    "trainer.max_steps=2",
    "trainer.val_check_interval=2",
    "trainer.limit_val_batches=1",
    "test=false",
]


def _train(overrides, tmp, out):
    proc = subprocess.run(
        [sys.executable, str(ROOT / "train.py"), *COMMON, f"paths.data_dir={tmp}/data", f"paths.output_dir={out}",
         *overrides],
        cwd=tmp, capture_output=True, text=True, timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


@pytest.mark.slow
def test_two_cpu_processes_match_one_with_the_same_total_meta_batch(tmp_path):
    _train(["data.meta_batch_size=4"], tmp_path, tmp_path / "single")
    proc = _train(["trainer=ddp", "trainer.accelerator=cpu", "trainer.devices=2", "data.meta_batch_size=2"],
                  tmp_path, tmp_path / "ddp")
    log = proc.stdout + proc.stderr
    assert "distributed_backend=gloo" in log and "Starting with 2 processes" in log
    single = torch.load(tmp_path / "single/checkpoints/last.ckpt", map_location="cpu", weights_only=True)
    ddp = torch.load(tmp_path / "ddp/checkpoints/last.ckpt", map_location="cpu", weights_only=True)
    assert single["global_step"] == ddp["global_step"] == 2
    for key, value in single["state_dict"].items():
        torch.testing.assert_close(ddp["state_dict"][key], value, rtol=1e-4, atol=1e-6, msg=key)
    # a 2-episode single-process run differs: the comparison can fail
    _train(["data.meta_batch_size=2"], tmp_path, tmp_path / "half")
    half = torch.load(tmp_path / "half/checkpoints/last.ckpt", map_location="cpu", weights_only=True)
    moved = max((half["state_dict"][k] - v).abs().max().item() for k, v in single["state_dict"].items())
    assert moved > 1e-6
