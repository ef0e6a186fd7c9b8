"""Running train.py / eval.py as a user does, for the tests that go through the real command line."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# a tiny reacher dataset (3 videos per task) and the fast debug budgets
TINY_REACHER = [
    "debug=fast",
    "data.videos_per_task=3",
    "+data.dataset_overrides.unseen_videos_per_task=3",
    "callbacks.progress_bar=null",
]


def run_script(script: str, overrides, cwd, timeout: int = 900, **kwargs) -> subprocess.CompletedProcess:
    """``python <script> <overrides>`` from ``cwd``; the caller checks the outcome."""
    return subprocess.run([sys.executable, str(ROOT / script), *overrides], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout, **kwargs)


def train_ok(base, overrides, tmp, out) -> subprocess.CompletedProcess:
    """train.py with ``base``, data in ``tmp/data``, the run in ``out``, then ``overrides``; must succeed."""
    proc = run_script("train.py", [*base, f"paths.data_dir={tmp}/data", f"paths.output_dir={out}", *overrides], tmp)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc
