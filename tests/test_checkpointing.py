"""The checkpoint callback keeps its best save across a move of the run folder, and ``best.ckpt`` is
the monitored best, not the final weights (real Lightning Trainer)."""

import logging
import shutil

import lightning as L
import pytest
import torch

from lfo import runs
from lfo.callbacks.checkpointing import ModelCheckpoint, relocated_state

# validation score at each validated step: the best is before the move, the resume only gets worse
SCORES = {2: 0.9, 4: 0.1}


class _ScriptedScore(L.LightningModule):
    def __init__(self):
        super().__init__()
        self.layer = torch.nn.Linear(3, 1)

    def training_step(self, batch, batch_idx):
        return self.layer(batch[0]).pow(2).mean()

    def validation_step(self, batch, batch_idx):
        self.log("val/score", torch.tensor(SCORES[self.global_step]))

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.1)


def _fit(folder, max_steps, ckpt_path=None, monitor="val/score") -> L.Trainer:
    data = torch.utils.data.DataLoader(torch.utils.data.TensorDataset(torch.randn(8, 3)), batch_size=4)
    checkpoint = ModelCheckpoint(dirpath=folder, filename="step_{step}", monitor=monitor, mode="max",
                                 save_last=True, save_top_k=1, enable_version_counter=False)
    trainer = L.Trainer(max_steps=max_steps, val_check_interval=2, logger=False, enable_progress_bar=False,
                        enable_model_summary=False, num_sanity_val_steps=0, callbacks=[checkpoint],
                        default_root_dir=folder)
    trainer.fit(_ScriptedScore(), data, data, ckpt_path=ckpt_path)
    return trainer


def _stopped_and_moved(tmp_path):
    _fit(tmp_path / "run", max_steps=2)
    moved = tmp_path / "moved"
    shutil.move(tmp_path / "run", moved)
    return moved.resolve()  # as Lightning stores folders


def test_a_moved_run_resumes_with_its_best_score_and_save(tmp_path):
    moved = _stopped_and_moved(tmp_path)
    checkpoint = _fit(moved, max_steps=4, ckpt_path=moved / "last.ckpt").checkpoint_callback
    assert checkpoint.best_model_score == pytest.approx(SCORES[2])  # not the worse step 4's
    assert checkpoint.best_model_path == str(moved / "step_step=2.ckpt")
    assert sorted(p.name for p in moved.glob("step_*.ckpt")) == ["step_step=2.ckpt"]  # no untracked second best
    assert checkpoint.last_model_path == str(moved / "last.ckpt")


def test_a_moved_run_without_its_best_file_starts_the_best_over_and_says_so(tmp_path, caplog):
    moved = _stopped_and_moved(tmp_path)
    (moved / "step_step=2.ckpt").unlink()  # only last.ckpt was copied
    with caplog.at_level(logging.WARNING, logger="lfo.callbacks.checkpointing"):
        checkpoint = _fit(moved, max_steps=4, ckpt_path=moved / "last.ckpt").checkpoint_callback
    assert "are not all in" in caplog.text
    assert checkpoint.best_model_score == pytest.approx(SCORES[4])
    assert checkpoint.best_model_path == str(moved / "step_step=4.ckpt")


def test_paths_outside_the_saved_folder_are_left_as_saved(tmp_path):
    (tmp_path / "new").mkdir()
    (tmp_path / "new" / "best.ckpt").touch()
    state = {"dirpath": "/old", "best_model_path": "/old/best.ckpt", "best_k_models": {"/old/best.ckpt": 0.5},
             "kth_best_model_path": "/old/best.ckpt", "last_model_path": "/elsewhere/last.ckpt", "best_model_score": 0.5}
    moved = relocated_state(state, str(tmp_path / "new"))
    assert moved["best_model_path"] == str(tmp_path / "new" / "best.ckpt")
    assert moved["best_k_models"] == {str(tmp_path / "new" / "best.ckpt"): 0.5}
    assert moved["last_model_path"] == "/elsewhere/last.ckpt"
    assert moved["dirpath"] == str(tmp_path / "new") and state["dirpath"] == "/old"  # a copy


@pytest.mark.parametrize(("monitor", "best_step"), [("val/score", 2), (None, 5)])
def test_best_ckpt_is_the_monitored_best_save_or_else_the_final_weights(tmp_path, monitor, best_step):
    # validations at steps 2 (best) and 4; the fit ends at 5, so best, last save and final all differ
    trainer = _fit(tmp_path, max_steps=5, monitor=monitor)
    final = tmp_path / "final.ckpt"
    trainer.save_checkpoint(final)
    runs.keep_best_checkpoint(trainer, tmp_path / "best.ckpt", final=final)
    best = torch.load(tmp_path / "best.ckpt", map_location="cpu", weights_only=True)
    assert best["global_step"] == best_step
    source = torch.load(tmp_path / "step_step=2.ckpt" if monitor else final, map_location="cpu", weights_only=True)
    for key, value in source["state_dict"].items():
        assert torch.equal(best["state_dict"][key], value), key
    assert not list(tmp_path.glob(".best.ckpt.*"))  # written through a temporary file, none left
