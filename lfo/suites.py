"""Experiments made of several runs (the paper's tables, the demo).

An experiment config with a ``suite`` block, e.g. ``configs/experiment/table1_a.yaml``, names its
columns as lists of overrides. ``python train.py experiment=table1_a`` then runs each column with
the very same ``lfo.training.train`` (one sub-folder each, in order, so a later column may start
from an earlier one's checkpoint: ``{classifier}`` in an override is that column's output folder),
and writes ``results/<name>.json`` plus a markdown table into ``docs/results.md``.

Kinds: ``table1`` (a localization panel: classifier and meta-learning columns) and ``table2`` (reward
sources x subtasks: a localizer is trained first, then one reward-learning column per clip source,
each ending in PPO through the ``PPOEvaluation`` callback).

``suite.resume=true`` skips a column whose folder already holds its ``metrics.json`` (written last,
so a finished column) and reads its metrics back; a column that was stopped mid-training (no
``metrics.json``, a ``checkpoints/last.ckpt``) continues from that checkpoint (``ckpt_path=``): an
interrupted experiment continues where it stopped.
``suite.only=[a,b]`` runs just those columns (the others are read back when finished), so that
independent columns can run in parallel processes on the same output folder. A variant experiment
drops an inherited column or reward source by setting it to null.

``suite.seeds=[0,1,2,3]`` runs every column once per seed (``seed=<s>``, in ``seed_<s>/<column>``),
except ``suite.shared_columns`` (Table II's localizer), trained once with the command line's seed
in ``<column>`` and used by every seed. The record then holds each cell's mean over the seeds,
with ``<cell>_seed_std`` and ``<cell>_per_seed`` beside it, and the markdown shows mean ± std.
"""

from __future__ import annotations

import json
import logging
import re
import shlex
import sys
import time
from pathlib import Path
from typing import Any, Collection

import numpy as np
from hydra import compose
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from lfo import paper, runs
from lfo.errors import LfoInputError
from lfo.training import train

log = logging.getLogger(__name__)


def _command_line() -> str:
    return "python train.py " + " ".join(shlex.quote(a) for a in sys.argv[1:])


def _present(mapping) -> dict:
    """The entries a variant experiment did not drop (set to null)."""
    return {name: value for name, value in (mapping or {}).items() if value is not None}


SUITE_KINDS = ("table1", "table2")


def _require_columns(suite: DictConfig, key: str, names, known=None) -> None:
    """Every name under ``key`` is a column of the experiment (``known``: the names allowed, by
    default the columns a variant did not drop)."""
    columns = list(_present(suite.columns))
    unknown = sorted(set(names) - set(columns if known is None else known))
    if unknown:
        raise LfoInputError(f"{key}: no column(s) {unknown} in experiment {suite.name}; it has {columns}")


def check_suite(suite: DictConfig) -> None:
    """The suite's own settings, checked before any column trains (a typo found hours later
    would cost the run): its kind, panel, seeds, and every column name it gives."""
    if suite.kind not in SUITE_KINDS:
        raise LfoInputError(f"suite.kind: expected one of {SUITE_KINDS}, got {suite.kind!r}")
    seeds = list(suite.get("seeds") or [])
    if len(set(seeds)) < len(seeds):
        raise LfoInputError(f"suite.seeds: each seed once, got {seeds}")
    shared_columns(suite)
    _require_columns(suite, "suite.extra_overrides", _present(suite.get("extra_overrides")))
    _require_columns(suite, "suite.only", suite.get("only") or [])
    if suite.kind == "table1":
        if suite.get("panel") not in paper.TABLE1:
            raise LfoInputError(f"suite.panel: expected one of {list(paper.TABLE1)}, got {suite.get('panel')!r}")
        return
    named = {f"suite.sources.{source}.column": spec.column for source, spec in _present(suite.sources).items()}
    named["suite.whole_task_column"] = suite.whole_task_column
    named.update({f"suite.report.{column}": column for column in _present(suite.get("report"))})
    for key, column in named.items():
        _require_columns(suite, key, [column])


def shared_columns(suite: DictConfig) -> list[str]:
    """The columns that ``suite.seeds`` trains once for all seeds. A name must be a column of the
    experiment; one a variant dropped (set to null) is ignored."""
    shared = list(suite.get("shared_columns") or [])
    _require_columns(suite, "suite.shared_columns", shared, known=suite.columns or {})
    return [name for name in shared if name in _present(suite.columns)]


def column_configs(cfg: DictConfig, base_overrides: list[str], seed: int | None = None) -> dict[str, tuple[Path, DictConfig]]:
    """Each column's output folder and composed config: the command line's overrides, then the
    column's own (``{column}`` filled with that column's folder), then ``suite.extra_overrides``
    of that column (a variant experiment's additions), then its ``paths.output_dir``.

    With ``seed`` (one of ``suite.seeds``), a column that is not shared runs in
    ``seed_<seed>/<column>`` with ``seed=<seed>`` after the command line's overrides."""
    suite = cfg.suite
    out = Path(cfg.paths.output_dir)
    base = [o for o in base_overrides if not o.startswith("paths.output_dir=")]
    columns = _present(suite.columns)
    shared = shared_columns(suite)
    per_seed = {name for name in columns if seed is not None and name not in shared}
    column_dirs = {name: out / f"seed_{seed}" / name if name in per_seed else out / name for name in columns}
    extras = _present(suite.get("extra_overrides"))
    _require_columns(suite, "suite.extra_overrides", extras)
    configs = {}
    for name, overrides in columns.items():
        overrides = list(overrides) + list(extras.get(name) or [])
        filled = [_fill_columns(str(o), column_dirs, name) for o in overrides]
        seeded = [f"seed={seed}"] if name in per_seed else []
        configs[name] = column_dirs[name], compose(
            config_name="train",
            overrides=base + seeded + filled + [f"paths.output_dir={column_dirs[name]}", "~suite"],
        )
    return configs


def _fill_columns(override: str, column_dirs: dict[str, Path], column: str) -> str:
    """``{other_column}`` in one of ``column``'s overrides -> that column's folder."""
    try:
        return override.format(**{k: str(v) for k, v in column_dirs.items()})
    except (KeyError, IndexError, ValueError) as error:
        raise LfoInputError(
            f"suite.columns.{column} (or suite.extra_overrides.{column}): {override!r} names {{...}} that is not a column "
            f"of this suite ({error}); columns: {sorted(column_dirs)}. Braces only name columns here, e.g. "
            f"model.init_from={{classifier}}/checkpoints/last.ckpt"
        ) from None


COLUMN_RECORD = "suite_column.json"


def _read_column(column_dir: Path) -> tuple[dict[str, float], float | None]:
    metrics = runs.scalar_metrics(json.loads((column_dir / "metrics.json").read_text()))
    record = column_dir / COLUMN_RECORD
    return metrics, json.loads(record.read_text()).get("wall_s") if record.is_file() else None


def _flat(config: dict, prefix: str = "") -> dict[str, Any]:
    flat = {}
    for key, value in config.items():
        if isinstance(value, dict) and value:
            flat.update(_flat(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def changed_settings(column_dir: Path, requested: DictConfig) -> list[str]:
    """The settings in which a finished column's saved ``config.yaml`` differs from the one requested
    now (folders, ``ckpt_path``, loggers, printing, the progress bar and DataLoader workers aside: they do
    not change the numbers, as every item is drawn from (seed, index)), as ``key: saved -> requested``."""
    path = column_dir / "config.yaml"
    if not path.is_file():
        return []
    try:
        now = _flat(OmegaConf.to_container(requested, resolve=True))
    except Exception:  # an interpolation this process cannot resolve: nothing to compare with
        return []
    saved = _flat(OmegaConf.to_container(OmegaConf.load(path), resolve=False))

    def leaves_the_numbers(key: str) -> bool:
        name = key.rpartition(".")[2]
        return key.startswith(("paths.", "ckpt_path", "print_config", "callbacks.progress_bar", "logger")) or \
            name.endswith(("_dir", "dirpath")) or name == "num_workers"

    def same(key: str) -> bool:
        # a setting added since the column ran, null by default, keeps the old behaviour (e.g. data.split_seed)
        return saved.get(key, "(absent)") == now.get(key, "(absent)") or (key not in saved and now.get(key) is None)

    return [f"{key}: {saved.get(key, '(absent)')!r} -> {now.get(key, '(absent)')!r}"
            for key in sorted(set(saved) | set(now)) if not leaves_the_numbers(key) and not same(key)]


def _saved_config(column_dir: Path) -> DictConfig | None:
    path = column_dir / "config.yaml"
    return OmegaConf.load(path) if (column_dir / "metrics.json").is_file() and path.is_file() else None


def run_columns(cfg: DictConfig, seed: int | None = None, read_back: Collection[str] = ()
                ) -> tuple[dict[str, dict[str, float]], dict[str, float | None], dict[str, DictConfig]]:
    """Train the columns in order (for one of ``suite.seeds``, or the run's seed when None);
    ``read_back``: columns an earlier seed already ran (the shared ones). Returns their
    metrics, wall times (None: unknown/not run) and composed configs."""
    suite = cfg.suite
    columns = _present(suite.columns)
    only = list(suite.get("only") or columns)
    _require_columns(suite, "suite.only", only)
    results, walls = {}, {}
    configs = column_configs(cfg, list(HydraConfig.get().overrides.task), seed)
    for name, (column_dir, column_cfg) in configs.items():
        finished = column_dir / "metrics.json"
        if name not in only or name in read_back or (suite.get("resume") and finished.is_file()):
            # run earlier or elsewhere (another process or machine, same output folder): read it back
            if finished.is_file():
                print(f"\n=== {suite.name}: column '{name}' already finished, reading {finished} ===")
                changed = changed_settings(column_dir, column_cfg)
                if changed:
                    log.warning("%s: column '%s' is read back as it finished, but it ran with other settings than "
                                "requested now (%d: %s%s); rerun it in another paths.output_dir to get the requested ones",
                                suite.name, name, len(changed), "; ".join(changed[:5]), " …" if len(changed) > 5 else "")
                results[name], walls[name] = _read_column(column_dir)
            else:
                results[name], walls[name] = {}, None
            continue
        print(f"\n=== {suite.name}: column '{name}' -> {column_dir} ===")
        record = {}
        last_ckpt = column_dir / "checkpoints" / "last.ckpt"
        if suite.get("resume") and last_ckpt.is_file() and column_cfg.get("ckpt_path") is None:
            print(f"=== {suite.name}: column '{name}' was stopped mid-training, resuming from {last_ckpt} ===")
            column_cfg.ckpt_path = record["resumed_from"] = str(last_ckpt)
        # a rerun that fails must not leave the last run's numbers in place, looking finished
        for stale in (finished, column_dir / COLUMN_RECORD):
            stale.unlink(missing_ok=True)
        started = time.time()
        results[name] = train(column_cfg)
        walls[name] = time.time() - started
        # a resumed column's wall time is this process's part only (the stopped one left no record)
        record["wall_s"] = walls[name]
        runs.atomic_write_text(column_dir / COLUMN_RECORD, json.dumps(record) + "\n")
    return results, walls, {name: column_cfg for name, (_, column_cfg) in configs.items()}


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


def ppo_steps(column_cfg: DictConfig | None) -> int | None:
    """PPO steps spent per subtask policy of a column (its PPOEvaluation callback's budget), every
    restart counted (:attr:`lfo.rl.ppo.PPOSettings.steps_per_policy`)."""
    callback = (column_cfg.get("callbacks") or {}).get("ppo_evaluation") if column_cfg is not None else None
    if callback is None:
        return None
    from lfo.rl.ppo import PPOSettings  # SB3 and pybullet load only for suites with PPO, not at every start

    return PPOSettings.from_dict(OmegaConf.to_container(callback.ppo, resolve=True)).steps_per_policy


def table2_body(suite: DictConfig, results: dict[str, dict[str, float]], steps: dict[str, int | None]) -> dict:
    """``{source: {"subtask_0": success, "subtask_1": success, "steps": PPO steps}, "whole_task": ...}``.

    Each reward source is read from the column ``suite.sources[source]`` names, under the metric
    prefix ``ppo/`` (or ``ppo_gt/`` for ``gt_reward``, trained beside a learned reward's PPO);
    ``steps`` maps each column to its PPO budget (columns may be run with different budgets)."""
    body: dict = {}
    for source, spec in _present(suite.sources).items():
        metrics = results.get(spec.column, {})
        row = {f"subtask_{k}": metrics.get(f"{spec.prefix}/success_rate_subtask_{k}") for k in range(suite.n_subtasks)}
        row["steps"] = steps.get(spec.column)
        body[source] = row
    whole = results.get(suite.whole_task_column, {})
    body["whole_task"] = whole.get("ppo/whole_task_success")
    return body


def table2_markdown(name: str, body: dict, record: dict, extra: dict[str, float | None]) -> str:
    lines = [
        *_heading(name, record),
        "PPO success rate over the evaluation episodes, per subtask (the demo's order; the paper: orange / green).",
        "",
        "| reward source | subtask 0 (ours) | subtask 1 (ours) | subtask 0 (paper) | subtask 1 (paper) | PPO steps per policy (all restarts) |",
        "|---|---|---|---|---|---|",
    ]
    for source, row in ((s, body[s]) for s in _value_keys(body) if s != "whole_task"):
        p0, p1 = (f"{v:.4f}" for v in paper.TABLE2[source]) if source in paper.TABLE2 else ("–", "–")
        lines.append(f"| {source} | {_cell(row, 'subtask_0')} | {_cell(row, 'subtask_1')} | {p0} | {p1} | "
                     f"{'–' if row.get('steps') is None else row['steps']} |")
    lines += ["", f"Whole two-step task, chained subtask policies: **{_cell(body, 'whole_task')}** (not in the paper)."]
    walls = record.get("column_wall_s") or {}
    if walls:
        lines += ["", "Wall time per column: " + ", ".join(
            f"{name} {'–' if wall is None else f'{wall:.0f} s'}" for name, wall in walls.items()) + "."]
    return "\n".join(lines + _extra_lines(extra)) + "\n"


def _extra_lines(extra: dict[str, float | None]) -> list[str]:
    """The further metrics printed under a table, one per line."""
    return [""] + [f"- {key}: {_cell(extra, key)}" for key in _value_keys(extra)] if extra else []


def _heading(name: str, record: dict) -> list[str]:
    """A table section's title and how it was made."""
    return [
        f"### {name}",
        "",
        f"Command: `{record['command']}`; seeds {record['seeds']}; wall time {record['wall_s']:.0f} s; "
        f"machine: {record['machine']}.",
        "",
    ]


def _fmt(value) -> str:
    return "–" if value is None else f"{value:.4f}"


def _cell(values: dict, key: str) -> str:
    """A value, as mean ± std over the seeds where ``suite.seeds`` gave several, and how many
    seeds had it where some did not."""
    spread, per_seed = values.get(f"{key}_seed_std"), values.get(f"{key}_per_seed") or []
    text = _fmt(values.get(key)) + ("" if spread is None else f" ± {spread:.4f}")
    missing = sum(v is None for v in per_seed)
    return text + (f" (n={len(per_seed) - missing})" if missing and values.get(key) is not None else "")


def _value_keys(values: dict) -> list[str]:
    """The keys of ``values`` that are cells, not the seeds' spread or list beside one."""
    return [k for k in values if not k.endswith(("_seed_std", "_per_seed"))]


def table1_extra(results: dict[str, dict[str, float]]) -> dict[str, float]:
    """What the meta-learning column chose on validation: the validation score of each decoding
    ``decoding=auto`` chose from, the Viterbi penalty where in use, and the views of each
    adaptation with the validation score of each count ``eval_symmetries=auto`` chose from."""
    meta = results.get("meta_learning", {})
    return {f"meta_learning: {key}": value for key, value in meta.items()
            if key.startswith(("test/val_miou_smoothed_", "test/val_miou_symmetries_"))
            or key in ("test/viterbi_penalty", "test/eval_symmetries")}


def table1_markdown(name: str, panel: str, rows: dict, record: dict, extra: dict[str, float | None]) -> str:
    lines = [
        *_heading(name, record),
        "| row | classifier (ours) | classifier (paper) | meta-learning (ours) | std | meta-learning (paper) | smoothed (ours) |",
        "|---|---|---|---|---|---|---|",
    ]
    for row, ours in rows.items():
        p_cls, p_meta = paper.TABLE1[panel][row]
        lines.append(
            f"| {row} | {_cell(ours, 'classifier')} | {p_cls:.4f} | {_cell(ours, 'meta_learning')} | "
            f"{_fmt(ours['meta_learning_std'])} | {p_meta:.4f} | {_cell(ours, 'smoothed')} |"
        )
    return "\n".join(lines + _extra_lines(extra)) + "\n"


def update_results_doc(doc: Path, name: str, markdown: str) -> None:
    """Replace this experiment's section of docs/results.md (between markers), or append it."""
    start, end = f"<!-- {name}:start -->", f"<!-- {name}:end -->"
    block = f"{start}\n{markdown}{end}"
    text = doc.read_text() if doc.exists() else "# Results\n"
    pattern = re.compile(re.escape(start) + r".*?" + re.escape(end), re.S)
    text = pattern.sub(lambda _: block, text) if pattern.search(text) else text.rstrip() + "\n\n" + block + "\n"
    runs.atomic_write_text(doc, text)


def _tabulate(cfg: DictConfig, results: dict, configs: dict[str, DictConfig]) -> tuple[dict, dict]:
    """One seed's record body (Table I rows or Table II cells) and the metrics printed under it
    (``suite.kind`` was checked by :func:`check_suite`)."""
    suite = cfg.suite
    if suite.kind == "table1":
        return table1_rows(suite.panel, results), table1_extra(results)
    # table2: a column read back reports the budget it was run with (its saved config), not today's
    steps = {name: ppo_steps(_saved_config(Path(column_cfg.paths.output_dir)) or column_cfg)
             for name, column_cfg in configs.items()}
    extra = {f"{column}: {key}": results.get(column, {}).get(key)
             for column, keys in _present(suite.get("report")).items() for key in keys}
    return table2_body(suite, results, steps), extra


def _is_measured(values: list) -> bool:
    """A measured number (float) in some seed, not a setting (an int such as the PPO steps, the
    same in all seeds, or None everywhere)."""
    present = [v for v in values if v is not None]
    if not present or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in present):
        return False
    return any(isinstance(v, float) for v in present) or len(set(present)) > 1


def mean_over_seeds(records: list):
    """The seeds' records (dicts of the same shape) merged, key by key. A measured number becomes
    its mean over the seeds that have it, with ``<key>_per_seed`` (None where a seed lacks it) and,
    where two or more seeds have it, ``<key>_seed_std`` (sample std, ddof 1) beside it; keys that
    are already a spread (``*_std``) are only averaged. Anything else is kept from the first seed."""
    merged = {}
    for key in dict.fromkeys(k for r in records for k in r):
        values = [r.get(key) for r in records]
        if all(isinstance(v, dict) for v in values):
            merged[key] = mean_over_seeds(values)
        elif len(records) > 1 and _is_measured(values):
            numbers = [float(v) for v in values if v is not None]
            merged[key] = float(np.mean(numbers))
            if not key.endswith("_std"):
                merged[f"{key}_per_seed"] = values
                if len(numbers) > 1:
                    merged[f"{key}_seed_std"] = float(np.std(numbers, ddof=1))
        else:
            merged[key] = values[0]
    return merged


def run_suite(cfg: DictConfig) -> dict:
    suite = cfg.suite
    started = time.time()
    check_suite(suite)
    seeds = [int(s) for s in suite.get("seeds") or []]
    shared = shared_columns(suite)
    bodies, extras, walls, unfinished = [], [], {}, []
    for i, seed in enumerate(seeds or [None]):
        results, seed_walls, configs = run_columns(cfg, seed, read_back=shared if i else ())
        unfinished += [name if seed is None else f"seed_{seed}/{name}" for name, metrics in results.items() if not metrics]
        body, extra = _tabulate(cfg, results, configs)
        bodies.append(body)
        extras.append(extra)
        walls.update({name if seed is None or name in shared else f"seed_{seed}/{name}": wall
                      for name, wall in seed_walls.items() if not (i and name in shared)})
    record = {
        "command": _command_line(),
        "seeds": seeds or [int(cfg.seed)],
        # the seed of the columns every seed shares (Table II's localizer)
        **({"shared_seed": int(cfg.seed)} if seeds and shared else {}),
        # the columns' own times (read back for resumed ones), so a resumed run reports the whole cost
        "wall_s": sum(w for w in walls.values() if w is not None) if walls else time.time() - started,
        "column_wall_s": walls,
        "machine": suite.get("machine", "2-core CPU"),
    }
    body, extra = mean_over_seeds(bodies), mean_over_seeds(extras)
    if suite.kind == "table1":
        markdown = table1_markdown(suite.name, suite.panel, body, record, extra)
    else:
        markdown = table2_markdown(suite.name, body, record, extra)
    payload = {**body, **record}
    runs.atomic_write_text(Path(cfg.paths.output_dir) / f"{suite.name}.json", json.dumps(payload, indent=2) + "\n")
    if unfinished:
        # a suite.only process before the others finish: its partial table must not replace a whole one
        print(f"\n=== {suite.name}: columns {unfinished} have not finished: the table is in "
              f"{Path(cfg.paths.output_dir) / f'{suite.name}.json'} only; the results file and document are written "
              f"once every column has finished (suite.resume=true reads them back) ===")
    else:
        results_dir = Path(suite.get("results_dir") or Path(cfg.paths.root_dir) / "results")
        runs.atomic_write_text(results_dir / f"{suite.name}.json", json.dumps(payload, indent=2) + "\n")
        if suite.get("results_doc"):
            update_results_doc(Path(suite.results_doc), suite.name, markdown)
    print("\n" + markdown)
    return payload
