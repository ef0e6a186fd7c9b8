"""Lightning's ``ModelCheckpoint``, keeping its best checkpoint when a run folder is moved.

A checkpoint stores the callback's folder (``dirpath``), its best score and the paths of its best
saves. Resumed from another folder (a run copied off a cluster, a suite column assembled from another
run), Lightning drops the best score and keeps only the old ``best_model_path``: the first
validation after the resume becomes "best" whatever its score, the real best file is left behind
untracked, and the test can run on worse weights or on a path that no longer exists. Here the saved
paths that lay in the old folder are read in the new one, and the state is restored as if the
folder had never moved, where those files are there.
"""

from __future__ import annotations

import logging
import os

from lightning.pytorch import callbacks

log = logging.getLogger(__name__)

_PATH_KEYS = ("best_model_path", "kth_best_model_path", "last_model_path")


def relocated_state(state: dict, new_dirpath: str) -> dict | None:
    """``state`` (a ``ModelCheckpoint.state_dict()``) with its files in ``new_dirpath`` instead of the
    saved ``dirpath``; None where a tracked best file is not in ``new_dirpath``."""
    old_dirpath = state["dirpath"]

    def moved(path: str) -> str:
        inside = bool(path) and os.path.dirname(path) == old_dirpath
        return os.path.join(new_dirpath, os.path.basename(path)) if inside else path

    best_k_models = {moved(path): score for path, score in (state.get("best_k_models") or {}).items()}
    paths = {key: moved(state[key]) for key in _PATH_KEYS if key in state}
    tracked = [path for path in (paths.get("best_model_path"), *best_k_models) if path]
    if not all(os.path.isfile(path) for path in tracked):
        return None
    return {**state, **paths, "best_k_models": best_k_models, "dirpath": new_dirpath}


class ModelCheckpoint(callbacks.ModelCheckpoint):
    """``ModelCheckpoint`` whose state survives a move of its folder (module docstring).

    Named as Lightning's so that its checkpoint key is the same: checkpoints written by either load into either.
    """

    def load_state_dict(self, state_dict: dict) -> None:
        saved_dirpath = state_dict.get("dirpath")
        if saved_dirpath and self.dirpath and saved_dirpath != self.dirpath:
            relocated = relocated_state(state_dict, self.dirpath)
            if relocated is None:
                log.warning("the checkpoint's best saves (from %s) are not all in %s: its best score is not "
                            "restored, and the first validation after the resume counts as the best",
                            saved_dirpath, self.dirpath)
            else:
                log.info("checkpoint folder moved from %s to %s: best score and saves read there",
                         saved_dirpath, self.dirpath)
                state_dict = relocated
        super().load_state_dict(state_dict)
