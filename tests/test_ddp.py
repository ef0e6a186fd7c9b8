"""``trainer=ddp``: meta-training in 2 CPU processes (gloo) with 2 episodes each matches one
process with 4 episodes a step (DDP averages the gradients of the ranks' meta-batches).

MAML, whose meta-gradient is back-propagated. (Reptile's, theta - mean(theta_adapted), is a
difference of nearly equal float32 weights: its rounding depends on how the mean is split, and
Adam turns that noise on near-zero components into steps of size lr.)"""


import pytest
import torch

from cli import TINY_REACHER, train_ok
from lfo import runs

COMMON = TINY_REACHER + [
    "model=maml_cnn3d",
    "model.first_order=true",
    "model.inner_params=head",
    "model.inner_steps=1",
    "+print_config=false",
    "trainer.max_steps=2",
    "trainer.val_check_interval=2",
    "trainer.limit_val_batches=1",
    "test=false",
]


def _train(overrides, tmp, out):
    return train_ok(COMMON, overrides, tmp, out)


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
    # a 2-episode single-process run is far off: the comparison can fail
    _train(["data.meta_batch_size=2"], tmp_path, tmp_path / "half")
    half = torch.load(tmp_path / "half/checkpoints/last.ckpt", map_location="cpu", weights_only=True)
    ddp_gap, half_gap = _distance(ddp, single), _distance(half, single)
    print(f"|w_ddp - w_single| = {ddp_gap:.3g}, |w_half - w_single| = {half_gap:.3g}")
    assert ddp_gap < 0.05 * half_gap, (ddp_gap, half_gap)
    # the weights, and what the nets compute; the conv biases feeding BatchNorm are left out:
    # BatchNorm cancels them, so their gradient is rounding noise that Adam scales to lr-size steps
    for key, value in single["state_dict"].items():
        if key.endswith(".weight"):
            torch.testing.assert_close(ddp["state_dict"][key], value, rtol=1e-4, atol=1e-5, msg=key)
    nets = [runs.load_module(tmp_path / run / "checkpoints/last.ckpt").net for run in ("single", "ddp")]
    snippets = torch.rand(4, 3, 16, 64, 64, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        logits = [net.train()(snippets) for net in nets]  # batch statistics, as the module uses
    torch.testing.assert_close(logits[1], logits[0], rtol=1e-4, atol=1e-4)


def _distance(a, b) -> float:
    return sum((a["state_dict"][k] - v).pow(2).sum().item() for k, v in b["state_dict"].items()) ** 0.5
