"""Both notebooks run top to bottom (nbclient, a real kernel) on tiny settings, and are stored
without outputs.

Tiny settings: each notebook has one cell tagged ``parameters``; the test inserts a cell right
after it that overrides those values (papermill's convention), so the notebooks themselves keep
settings that show something to a reader.
"""

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"

TINY = {
    "01_quickstart.ipynb": {
        "VIDEOS_PER_TASK": 4,
        "N_TASKS": 2,
        "META_BATCH_SIZE": 2,
        "MAX_STEPS": 2,
        "EVAL_PAIRS_PER_TASK": 2,
    },
    "02_reward_and_ppo.ipynb": {
        "VIDEOS_PER_TASK": 6,
        "REWARD_STEPS": 20,
        "PPO_TIMESTEPS": 512,
        "PPO_N_STEPS": 256,
        "EVAL_EPISODES": 2,
    },
}


def _with_parameters(notebook, values: dict) -> nbformat.NotebookNode:
    tagged = [i for i, cell in enumerate(notebook.cells) if "parameters" in cell.metadata.get("tags", [])]
    assert len(tagged) == 1, "a notebook needs exactly one cell tagged 'parameters'"
    source = "\n".join(f"{name} = {value!r}" for name, value in values.items())
    injected = nbformat.v4.new_code_cell(source, metadata={"tags": ["injected-parameters"]})
    notebook.cells.insert(tagged[0] + 1, injected)
    return notebook


@pytest.mark.parametrize("name", sorted(TINY))
def test_notebook_is_stored_without_outputs(name):
    notebook = nbformat.read(NOTEBOOKS / name, as_version=4)
    nbformat.validate(notebook)
    for cell in notebook.cells:
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, f"{name}: outputs not stripped"


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(TINY))
def test_notebook_runs_on_tiny_settings(name, tmp_path):
    notebook = nbformat.read(NOTEBOOKS / name, as_version=4)
    values = {"OUTPUT_DIR": str(tmp_path / "outputs"), "DATA_DIR": str(tmp_path / "data"), **TINY[name]}
    notebook = _with_parameters(notebook, values)
    before = sorted(NOTEBOOKS.iterdir())
    client = NotebookClient(notebook, timeout=600, kernel_name="python3",
                            resources={"metadata": {"path": str(NOTEBOOKS)}})
    client.execute()
    # every figure the notebook promises was drawn, and nothing went to the notebooks folder
    images = [o for cell in notebook.cells if cell.cell_type == "code" for o in cell.outputs
              if "image/png" in o.get("data", {})]
    assert images, f"{name}: no figure in the outputs"
    unrendered = [o for cell in notebook.cells if cell.cell_type == "code" for o in cell.outputs
                  if o.get("data", {}).get("text/plain", "").startswith("<Figure") and "image/png" not in o["data"]]
    assert not unrendered, f"{name}: a figure came out as text, not as an image"
    assert sorted(NOTEBOOKS.iterdir()) == before, "the notebook wrote into notebooks/ instead of OUTPUT_DIR"
