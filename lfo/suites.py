"""Experiments made of several runs (the paper's tables, the demo).

An experiment config with a ``suite`` block, e.g. ``configs/experiment/table1_a.yaml``, names its
columns as lists of overrides. ``python train.py experiment=table1_a`` then runs each column with
the very same ``lfo.training.train`` (one sub-folder each, in order, so a later column may start
from an earlier one's checkpoint: ``{classifier}`` in an override is that column's output folder),
and writes ``results/<name>.json`` plus a markdown table into ``docs/results.md``.
"""

from __future__ import annotations

import json
import re
import shlex
import sys
import time
from pathlib import Path

from hydra import compose
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from lfo import paper, runs
from lfo.training import train


def _command_line() -> str:
    return "python train.py " + " ".join(shlex.quote(a) for a in sys.argv[1:])


def run_columns(cfg: DictConfig) -> dict[str, dict[str, float]]:
    suite = cfg.suite
    out = Path(cfg.paths.output_dir)
    base = [o for o in HydraConfig.get().overrides.task if not o.startswith("paths.output_dir=")]
    column_dirs = {name: out / name for name in suite.columns}
    results = {}
    for name, overrides in suite.columns.items():
        filled = [str(o).format(**{k: str(v) for k, v in column_dirs.items()}) for o in overrides]
        column_cfg = compose(
            config_name="train",
            overrides=base + filled + [f"paths.output_dir={column_dirs[name]}", "~suite"],
        )
        print(f"\n=== {suite.name}: column '{name}' -> {column_dirs[name]} ===")
        results[name] = train(column_cfg)
    return results


def table1_rows(panel: str, results: dict[str, dict[str, float]]) -> dict[str, dict[str, float | None]]:
    rows = {}
    classifier, meta = results.get("classifier", {}), results.get("meta_learning", {})
    for row in paper.TABLE1[panel]:
        rows[row] = {
            "classifier": classifier.get(f"test/miou_{row}"),
            "meta_learning": meta.get(f"test/miou_{row}"),
            "meta_learning_std": meta.get(f"test/miou_{row}_std"),
            "smoothed": meta.get(f"test/miou_smoothed_{row}"),
        }
    return rows


def _fmt(value) -> str:
    return "–" if value is None else f"{value:.4f}"


def table1_markdown(name: str, panel: str, rows: dict, record: dict) -> str:
    lines = [
        f"### {name}",
        "",
        f"Command: `{record['command']}`; seeds {record['seeds']}; wall time {record['wall_s']:.0f} s; "
        f"machine: {record['machine']}.",
        "",
        "| row | classifier (ours) | classifier (paper) | meta-learning (ours) | std | meta-learning (paper) | smoothed (ours) |",
        "|---|---|---|---|---|---|---|",
    ]
    for row, ours in rows.items():
        p_cls, p_meta = paper.TABLE1[panel][row]
        lines.append(
            f"| {row} | {_fmt(ours['classifier'])} | {p_cls:.4f} | {_fmt(ours['meta_learning'])} | "
            f"{_fmt(ours['meta_learning_std'])} | {p_meta:.4f} | {_fmt(ours['smoothed'])} |"
        )
    return "\n".join(lines) + "\n"


def update_results_doc(doc: Path, name: str, markdown: str) -> None:
    """Replace this experiment's section of docs/results.md (between markers), or append it."""
    start, end = f"<!-- {name}:start -->", f"<!-- {name}:end -->"
    block = f"{start}\n{markdown}{end}"
    text = doc.read_text() if doc.exists() else "# Results\n"
    pattern = re.compile(re.escape(start) + r".*?" + re.escape(end), re.S)
    text = pattern.sub(lambda _: block, text) if pattern.search(text) else text.rstrip() + "\n\n" + block + "\n"
    runs.atomic_write_text(doc, text)


def run_suite(cfg: DictConfig) -> dict:
    suite = cfg.suite
    started = time.time()
    results = run_columns(cfg)
    record = {
        "command": _command_line(),
        "seeds": [int(cfg.seed)],
        "wall_s": time.time() - started,
        "machine": suite.get("machine", "2-core CPU"),
    }
    if suite.kind == "table1":
        body = table1_rows(suite.panel, results)
        markdown = table1_markdown(suite.name, suite.panel, body, record)
    else:
        raise ValueError(f"suite.kind: unknown kind '{suite.kind}' (expected: table1)")
    payload = {**body, **record}
    results_dir = Path(suite.get("results_dir") or Path(cfg.paths.root_dir) / "results")
    runs.atomic_write_text(results_dir / f"{suite.name}.json", json.dumps(payload, indent=2) + "\n")
    runs.atomic_write_text(Path(cfg.paths.output_dir) / f"{suite.name}.json", json.dumps(payload, indent=2) + "\n")
    if suite.get("results_doc"):
        update_results_doc(Path(suite.results_doc), suite.name, markdown)
    print("\n" + markdown)
    return payload
