"""Reacher demonstration videos: generation (both cores) and the HDF5 store.

A *task* is a set of goal colour ids; a video of it shows ``n_shown`` targets (the task's
colours plus distractors from the split's other colours, in random places), and the scripted
expert reaches the task's colours in a random order. Labels are per frame: the colour id of the
goal being pursued. A demo is rejected (and regenerated with the next seed of its own seed
sequence) if it reaches ``max_frames`` frames or if any subtask lasts ``short_subtask_frames``
frames or fewer (the original rule: 500 and 50).

Frame ``t`` of a video is the image *before* action ``t``; ``frames``, ``labels``, ``states``
and ``actions`` all have one row per step; the terminal image after the last step is not kept.

Presets (REFERENCE §2, paper §V.A); every value is a primitive, so a Hydra config can override
any of them (:func:`resolve_config` fills a partial dict from its ``preset``):

- ``A``: colours 0..3, the 6 pairs, 100 videos each, all 4 colours shown; ``test_unseen``: the
  same with colours 4..7.
- ``B``: colours 0..5, the 20 triples, 40 videos each, 4 shown (3 goals + 1 distractor from the
  3 other colours); ``test_unseen``: colours 6..11.
- ``C``: colours 0..35, 2-step tasks, 3 videos each, 4 shown (2 distractors from the other 34).
  All 630 pairs would be 1 890 videos per split; the default keeps ``n_tasks: 180`` pairs chosen
  so that every colour is in the same number of tasks (10), see :func:`choose_tasks`.
  ``test_unseen``: the same with colours 36..71; ``test_bad_policy`` (under-damped expert) and
  ``test_three_joint`` (3-joint arm): the 6 pairs of colours 36..39, 20 videos each (the paper
  says "4 different colours"; C's training colours already use all 18 hues at two levels, so
  these come from the unseen-task palette, see :mod:`lfo.envs.colors`).
- Every preset resamples the start pose until the fingertip is 0.15 from the first goal
  (``min_start_distance``); with the original start distribution 12% of demos are rejected.

File layout (HDF5, one group per split, all videos of a split concatenated so that a whole split
loads with one read per array): ``frames (N,H,W,3) uint8``, ``labels (N,) int64``,
``states (N,S) float32``, ``actions (N,J) float32`` (chunked, compressed: lzf by default), and
per video ``video_start``, ``video_length``, ``task_id``, ``colors (V,n_shown)``,
``goal_sequence (V,k)``, ``env_seed``, ``attempts``; per task ``tasks (n_tasks,k)``. Root
attributes: ``lfo_format``, ``format_version``, ``manifest`` (JSON) and ``complete`` (written
last, so an interrupted write never looks valid; the file is also written under a temporary
name and renamed when complete).
"""

import hashlib
import itertools
import json
import logging
import math
import multiprocessing
import os
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from lfo.errors import LfoInputError

log = logging.getLogger(__name__)

GENERATOR_VERSION = 1
MAX_ATTEMPTS = 100  # per video, before generation gives up
FORMAT_NAME = "lfo.reacher_videos"
FORMAT_VERSION = 1

_COMMON = {
    "seed": 0,
    "n_shown": 4,
    "n_tasks": None,  # None: every combination of `task_length` colours
    "image_size": 64,
    "max_frames": 500,
    "short_subtask_frames": 50,
    "completion_radius": 0.05,
    "completion_window": 40,
    "completion_count": 36,
    # The original start pose puts the fingertip on the first goal in ~4% of episodes, which
    # the rejection rule then discards (subtask too short); resampling the start pose until
    # the fingertip is this far from the first goal keeps ~100% of the demos.
    "min_start_distance": 0.15,
    "expert": "pd",
    "n_joints": 2,
    "compression": "lzf",
    "extra_tests": [],
    "extra_test_colors": [],
    "extra_test_videos_per_task": 0,
}

PRESETS: dict[str, dict] = {
    "A": {
        **_COMMON,
        "preset": "A",
        "colors": [0, 1, 2, 3],
        "unseen_colors": [4, 5, 6, 7],
        "task_length": 2,
        "videos_per_task": 100,
        "unseen_videos_per_task": 100,
    },
    "B": {
        **_COMMON,
        "preset": "B",
        "colors": list(range(0, 6)),
        "unseen_colors": list(range(6, 12)),
        "task_length": 3,
        "videos_per_task": 40,
        "unseen_videos_per_task": 40,
    },
    "C": {
        **_COMMON,
        "preset": "C",
        "colors": list(range(0, 36)),
        "unseen_colors": list(range(36, 72)),
        "task_length": 2,
        "n_tasks": 180,
        "videos_per_task": 3,
        "unseen_videos_per_task": 3,
        "extra_tests": ["bad_policy", "three_joint"],
        "extra_test_colors": [36, 37, 38, 39],
        "extra_test_videos_per_task": 20,
    },
}

# Extra meta-test splits: name -> what differs from the training split.
EXTRA_TESTS = {
    "bad_policy": {"split": "test_bad_policy", "expert": "underdamped", "n_joints": 2},
    "three_joint": {"split": "test_three_joint", "expert": "pd", "n_joints": 3},
}


@dataclass
class Video:
    """One demonstration. ``labels`` are global colour ids of the goal pursued at each frame."""

    frames: np.ndarray  # (T, H, W, 3) uint8
    labels: np.ndarray  # (T,) int64
    states: np.ndarray  # (T, S) float32
    actions: np.ndarray  # (T, n_joints) float32
    task_id: int
    colors: np.ndarray  # (n_shown,) int64, colour ids of the shown targets, by target index
    goal_sequence: np.ndarray  # (k,) int64, colour ids in the order reached

    def __len__(self) -> int:
        return len(self.frames)


class DatasetFileError(LfoInputError):
    """A video store file that is missing, corrupt, truncated, foreign or incomplete."""


# --------------------------------------------------------------------------------- configuration
def resolve_config(preset_cfg: dict) -> dict:
    """The full generating config: ``PRESETS[preset_cfg["preset"]]`` updated by ``preset_cfg``.

    Raises ValueError on unknown keys or impossible values.
    """
    if not isinstance(preset_cfg, dict) and hasattr(preset_cfg, "items"):
        preset_cfg = dict(preset_cfg.items())
    if "preset" not in preset_cfg:
        raise ValueError(f"reacher dataset config needs a 'preset' key (one of {sorted(PRESETS)})")
    name = preset_cfg["preset"]
    if name not in PRESETS:
        raise ValueError(f"unknown reacher preset {name!r} (expected one of {sorted(PRESETS)})")
    unknown = sorted(set(preset_cfg) - set(PRESETS[name]))
    if unknown:
        raise ValueError(f"unknown reacher dataset keys {unknown} (known: {sorted(PRESETS[name])})")
    config = {**PRESETS[name], **{k: _primitive(v) for k, v in preset_cfg.items()}}
    _validate(config)
    return config


def _primitive(value):
    """Plain Python values (Hydra ListConfig, numpy ints) so the config hashes and serialises."""
    if isinstance(value, (list, tuple)) or (hasattr(value, "__iter__") and not isinstance(value, (str, dict))):
        return [_primitive(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def _validate(config: dict) -> None:
    from lfo.envs.colors import N_COLORS

    def fail(key, expected):
        raise ValueError(f"reacher dataset config: {key}={config[key]!r}, expected {expected}")

    for key in ("colors", "unseen_colors", "extra_test_colors"):
        ids = config[key]
        if any(not isinstance(c, int) or not 0 <= c < N_COLORS for c in ids) or len(set(ids)) != len(ids):
            fail(key, f"distinct colour ids in 0..{N_COLORS - 1}")
    k = config["task_length"]
    if not isinstance(k, int) or not 1 <= k <= 4:
        fail("task_length", "an int in 1..4")
    if not isinstance(config["n_shown"], int) or not k <= config["n_shown"] <= 4:
        fail("n_shown", f"an int in task_length ({k})..4 (one target per quadrant)")
    overlap = sorted(set(config["unseen_colors"]) & set(config["colors"]))
    if overlap:
        fail("unseen_colors", f"colours no training task shows (the unseen-task test); {overlap} are in colors")
    for key in ("colors", "unseen_colors"):
        if config[key] and len(config[key]) < config["n_shown"]:
            fail(key, f"at least n_shown ({config['n_shown']}) colours")
    for key in ("videos_per_task", "max_frames", "completion_window", "completion_count", "image_size"):
        if not isinstance(config[key], int) or config[key] < 1:
            fail(key, "a positive int")
    for key in ("unseen_videos_per_task", "extra_test_videos_per_task", "short_subtask_frames", "seed"):
        if not isinstance(config[key], int) or config[key] < 0:
            fail(key, "a non-negative int")
    if config["completion_count"] > config["completion_window"]:
        fail("completion_count", f"at most completion_window ({config['completion_window']})")
    n_tasks = config["n_tasks"]
    n_combinations = math.comb(len(config["colors"]), k)
    if n_tasks is not None and (not isinstance(n_tasks, int) or not 1 <= n_tasks <= n_combinations):
        fail("n_tasks", f"null (all) or an int in 1..{n_combinations} (combinations of {k} of {len(config['colors'])} colours)")
    if config["expert"] not in ("pd", "underdamped"):
        fail("expert", "'pd' or 'underdamped'")
    if config["n_joints"] not in (2, 3):
        fail("n_joints", "2 or 3")
    if config["compression"] not in ("lzf", "gzip", None):
        fail("compression", "'lzf', 'gzip' or null")
    if any(name not in EXTRA_TESTS for name in config["extra_tests"]):
        fail("extra_tests", f"names from {sorted(EXTRA_TESTS)}")
    if config["extra_tests"] and config["extra_test_videos_per_task"] and len(config["extra_test_colors"]) < config["n_shown"]:
        fail("extra_test_colors", f"at least n_shown ({config['n_shown']}) colours")


def config_hash(config: dict) -> str:
    """Hash of everything that determines the file's contents."""
    payload = json.dumps({"config": config, "generator_version": GENERATOR_VERSION}, sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()


def dataset_path(preset_cfg: dict, data_dir) -> Path:
    config = resolve_config(preset_cfg)
    return Path(data_dir) / f"reacher_{config['preset']}_{config_hash(config)[:12]}.h5"


def choose_tasks(colors: list[int], task_length: int, n_tasks: int | None, rng: np.random.Generator) -> list[tuple[int, ...]]:
    """Tasks (sorted tuples of colour ids): all combinations, or ``n_tasks`` of them picked
    greedily from a shuffled list so that every colour appears in as equal a number of tasks
    as possible."""
    combinations = list(itertools.combinations(sorted(colors), task_length))
    if n_tasks is None or n_tasks >= len(combinations):
        return combinations
    order = rng.permutation(len(combinations))
    remaining = [combinations[i] for i in order]
    uses = {c: 0 for c in colors}
    chosen = []
    for _ in range(n_tasks):
        best = min(range(len(remaining)), key=lambda i: sum(uses[c] for c in remaining[i]))
        task = remaining.pop(best)
        chosen.append(task)
        for c in task:
            uses[c] += 1
    return sorted(chosen)


def split_plans(config: dict) -> list[dict]:
    """What each split holds: name, colour pool, tasks, videos per task, expert, arm."""
    plans = []
    rng = np.random.default_rng([config["seed"], 7])  # only for choosing the task subset
    base = {"expert": config["expert"], "n_joints": config["n_joints"]}
    plans.append({"split": "train", "colors": config["colors"], "videos_per_task": config["videos_per_task"],
                  "tasks": choose_tasks(config["colors"], config["task_length"], config["n_tasks"], rng), **base})
    if config["unseen_videos_per_task"] > 0 and config["unseen_colors"]:
        plans.append({"split": "test_unseen", "colors": config["unseen_colors"],
                      "videos_per_task": config["unseen_videos_per_task"],
                      "tasks": choose_tasks(config["unseen_colors"], config["task_length"], config["n_tasks"], rng), **base})
    if config["extra_test_videos_per_task"] > 0:
        for name in config["extra_tests"]:
            extra = EXTRA_TESTS[name]
            plans.append({"split": extra["split"], "colors": config["extra_test_colors"],
                          "videos_per_task": config["extra_test_videos_per_task"],
                          "tasks": choose_tasks(config["extra_test_colors"], config["task_length"], None, rng),
                          "expert": extra["expert"], "n_joints": extra["n_joints"]})
    return plans


# --------------------------------------------------------------------------------- generation
_WORKER_ENVS: dict = {}


def _worker_env(config: dict, n_joints: int):
    """One env per arm type per process (each with its own pybullet client)."""
    from lfo.envs.reacher import MultiReacherEnv

    key = (n_joints, config["n_shown"], config["image_size"], config["completion_radius"],
           config["completion_window"], config["completion_count"])
    if key not in _WORKER_ENVS:
        _WORKER_ENVS[key] = MultiReacherEnv(
            n_targets=config["n_shown"], n_joints=n_joints, image_size=config["image_size"],
            completion_radius=config["completion_radius"], completion_window=config["completion_window"],
            completion_count=config["completion_count"], goal_sequence=tuple(range(config["task_length"])),
        )
    return _WORKER_ENVS[key]


def _record_demo(env, expert, config: dict, shown: list[int], order: list[int], env_seed: int, render: bool = True):
    """Roll the expert out once; returns the arrays, or None if the rejection rule rejects it.

    ``render=False`` skips the images (frames is then None): for measuring acceptance rates.
    """
    from lfo.envs.colors import color_rgb

    goal_targets = [shown.index(c) for c in order]
    obs, info = env.reset(seed=env_seed, options={
        "colors": [color_rgb(c) for c in shown], "goal_sequence": goal_targets,
        "min_start_distance": config["min_start_distance"]})
    frames, labels, states, actions = [], [], [], []
    subtask_start = 0
    while True:
        frames.append(env.render() if render else None)
        labels.append(order[info["subtask"]])
        states.append(env.get_state())
        action = expert.act(obs)
        actions.append(action)
        obs, _, terminated, _, info = env.step(action)
        n_frames = len(frames)
        if info["subtask_completed"]:
            if n_frames - subtask_start <= config["short_subtask_frames"]:
                return None
            subtask_start = n_frames
        if terminated:
            break
        if n_frames >= config["max_frames"]:
            return None
    return (np.stack(frames) if render else None, np.asarray(labels, dtype=np.int64), np.stack(states).astype(np.float32),
            np.stack(actions).astype(np.float32))


def draw_attempt(job: dict, attempt: int) -> tuple[list[int], list[int], int]:
    """(shown colour ids by target index, goal colour ids in order, env seed) of one attempt."""
    config = job["config"]
    task = [int(c) for c in job["task"]]
    others = [c for c in job["colors"] if c not in task]
    rng = np.random.default_rng([config["seed"], job["split_index"], job["task_id"], job["video_index"], attempt])
    n_distractors = config["n_shown"] - len(task)
    distractors = [int(c) for c in rng.choice(others, size=n_distractors, replace=False)] if n_distractors else []
    shown = [int(c) for c in rng.permutation(task + distractors)]
    order = [int(c) for c in rng.permutation(task)]
    return shown, order, int(rng.integers(2**31 - 1))


def generate_video(job: dict) -> dict:
    """One accepted demo for ``job`` (config, split plan fields, task, video index).

    Attempt ``a`` draws everything (distractors, placement of the colours, goal order, env seed)
    from ``default_rng([seed, split index, task index, video index, a])``, so the result does not
    depend on the number of worker processes.
    """
    from lfo.envs.experts import make_expert

    config = job["config"]
    env = _worker_env(config, job["n_joints"])
    expert = make_expert(job["expert"], job["n_joints"])
    for attempt in range(MAX_ATTEMPTS):
        shown, order, env_seed = draw_attempt(job, attempt)
        demo = _record_demo(env, expert, config, shown, order, env_seed)
        if demo is not None:
            frames, labels, states, actions = demo
            return {"frames": frames, "labels": labels, "states": states, "actions": actions,
                    "task_id": job["task_id"], "colors": np.asarray(shown, dtype=np.int64),
                    "goal_sequence": np.asarray(order, dtype=np.int64), "env_seed": env_seed,
                    "attempts": attempt + 1}
    raise RuntimeError(
        f"no acceptable demo after {MAX_ATTEMPTS} attempts for split {job['split']} task {task} video {job['video_index']}"
    )


def plan_jobs(config: dict, plan: dict, split_index: int) -> list[dict]:
    return [
        {"config": config, "split": plan["split"], "split_index": split_index, "task_id": task_id,
         "task": task, "video_index": v, "colors": plan["colors"], "expert": plan["expert"],
         "n_joints": plan["n_joints"]}
        for task_id, task in enumerate(plan["tasks"])
        for v in range(plan["videos_per_task"])
    ]


def _fresh_worker() -> None:
    # A forked worker must not reuse envs (pybullet clients) copied from its parent.
    _WORKER_ENVS.clear()


def _iter_videos(jobs: list[dict], n_workers: int):
    """Generated demos in job order, from ``n_workers`` processes.

    Workers are forked where the platform allows it: unlike "spawn", fork does not re-import
    the caller's ``__main__`` (no ``if __name__ == "__main__"`` guard needed) and starts in
    milliseconds; the workers only run numpy and pybullet, never torch.
    """
    if n_workers <= 1 or len(jobs) <= 1:
        for job in jobs:
            yield generate_video(job)
        return
    method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
    with multiprocessing.get_context(method).Pool(n_workers, initializer=_fresh_worker) as pool:
        yield from pool.imap(generate_video, jobs, chunksize=1)


class _SplitWriter:
    """Appends videos of one split to resizable, chunked, compressed datasets."""

    def __init__(self, group: h5py.Group, config: dict, plan: dict, state_dim: int):
        size = config["image_size"]
        compression = config["compression"]
        frame_chunk = max(1, (1 << 20) // (size * size * 3))  # ~1 MiB chunks: fast whole-split reads
        self.group = group

        def dataset(name, shape, dtype, chunk_rows):
            return group.create_dataset(name, shape=(0, *shape), maxshape=(None, *shape), dtype=dtype,
                                        chunks=(chunk_rows, *shape), compression=compression)

        self.frames = dataset("frames", (size, size, 3), np.uint8, frame_chunk)
        self.labels = dataset("labels", (), np.int64, 4096)
        self.states = dataset("states", (state_dim,), np.float32, 1024)
        self.actions = dataset("actions", (plan["n_joints"],), np.float32, 4096)
        self.per_video = {key: [] for key in ("video_start", "video_length", "task_id", "colors",
                                              "goal_sequence", "env_seed", "attempts")}
        self.n_frames = 0
        group.create_dataset("tasks", data=np.asarray(plan["tasks"], dtype=np.int64))

    def append(self, video: dict) -> None:
        length = len(video["frames"])
        start = self.n_frames
        for dataset, key in ((self.frames, "frames"), (self.labels, "labels"),
                             (self.states, "states"), (self.actions, "actions")):
            dataset.resize(start + length, axis=0)
            dataset[start:] = video[key]
        self.n_frames += length
        self.per_video["video_start"].append(start)
        self.per_video["video_length"].append(length)
        for key in ("task_id", "colors", "goal_sequence", "env_seed", "attempts"):
            self.per_video[key].append(video[key])

    def finish(self) -> dict:
        for key, values in self.per_video.items():
            self.group.create_dataset(key, data=np.asarray(values, dtype=np.int64))
        attempts = np.asarray(self.per_video["attempts"])
        return {"n_videos": len(attempts), "n_frames": int(self.n_frames),
                "rejected": int(np.sum(attempts - 1)), "mean_length": float(self.n_frames / max(1, len(attempts)))}


def generate_dataset(preset_cfg: dict, path, n_workers: int | None = None, progress: bool = True) -> dict:
    """Generate the whole dataset into ``path`` (via a temporary file, renamed when complete).

    Returns the manifest.
    """
    from lfo import __version__
    from lfo.envs.reacher import state_dim

    config = resolve_config(preset_cfg)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if n_workers is None:
        n_workers = os.cpu_count() or 1
    plans = split_plans(config)
    tmp_path = path.with_name(f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    started = time.perf_counter()
    manifest = {"preset": config["preset"], "seed": config["seed"], "generator_version": GENERATOR_VERSION,
                "format_version": FORMAT_VERSION, "lfo_version": __version__, "config": config,
                "config_hash": config_hash(config), "splits": {}}
    try:
        with h5py.File(tmp_path, "w") as store:
            store.attrs["lfo_format"] = FORMAT_NAME
            store.attrs["format_version"] = FORMAT_VERSION
            writers, jobs = {}, []
            for split_index, plan in enumerate(plans):
                group = store.create_group(plan["split"])
                group.attrs["n_joints"] = plan["n_joints"]
                group.attrs["expert"] = plan["expert"]
                group.attrs["colors"] = np.asarray(plan["colors"], dtype=np.int64)
                writers[plan["split"]] = _SplitWriter(group, config, plan, state_dim(plan["n_joints"], config["n_shown"]))
                jobs += plan_jobs(config, plan, split_index)
            # One pool for every split: workers start once.
            bar = _progress_bar(len(jobs), f"reacher preset {config['preset']}", progress)
            n_frames = 0
            for job, video in zip(jobs, _iter_videos(jobs, n_workers)):
                writers[job["split"]].append(video)
                n_frames += len(video["frames"])
                bar.update(1)
                bar.set_postfix(split=job["split"], frames=n_frames, refresh=False)
            bar.close()
            for plan in plans:
                summary = writers[plan["split"]].finish()
                summary.update({"n_tasks": len(plan["tasks"]), "n_joints": plan["n_joints"],
                                "expert": plan["expert"], "colors": plan["colors"]})
                manifest["splits"][plan["split"]] = summary
            manifest["split_order"] = [plan["split"] for plan in plans]
            manifest["generation_seconds"] = round(time.perf_counter() - started, 2)
            manifest["created_utc"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
            store.attrs["manifest"] = json.dumps(manifest, sort_keys=True)
            store.attrs["complete"] = True  # last: a file without it is an interrupted write
        os.replace(tmp_path, path)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise
    return manifest


def _progress_bar(total: int, description: str, enabled: bool):
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=description, unit="video", disable=not enabled, leave=False)


def ensure_dataset(preset_cfg: dict, data_dir, n_workers: int | None = None, progress: bool = True) -> Path:
    """Path of the dataset for ``preset_cfg`` in ``data_dir``, generating it if absent.

    The file name carries a hash of the generating config, so a changed config generates a new
    file and an unchanged one reuses the existing file. An existing file that is corrupt or was
    made from another config raises :class:`DatasetFileError` (delete it to regenerate).
    """
    config = resolve_config(preset_cfg)
    path = dataset_path(config, data_dir)
    if path.exists():
        store = VideoStore(path)
        if store.manifest.get("config") != config:
            raise DatasetFileError(
                f"{path}: holds a dataset generated from another config than its name says; delete it to regenerate"
            )
        return path
    # a mistyped data_dir generates a new copy: say where, so that it is seen
    log.info("no dataset for this config in %s: generating %s", Path(data_dir).resolve(), path.name)
    generate_dataset(config, path, n_workers=n_workers, progress=progress)
    return path


# --------------------------------------------------------------------------------- reading
_FRAME_KEYS = ("frames", "labels", "states", "actions")
_VIDEO_KEYS = ("video_start", "video_length", "task_id", "colors", "goal_sequence", "env_seed", "attempts")


class VideoStore:
    """Read-only view of a video store file; validated on opening.

    The file is opened per call (never held open), so a store can be shared with DataLoader
    workers.
    """

    def __init__(self, path):
        self.path = Path(path)
        if not self.path.is_file():
            raise DatasetFileError(f"{self.path}: no such video store file")
        with self._open() as store:
            self.manifest = self._check_root(store)
            for split in self.manifest["splits"]:
                self._check_split(store, split)

    @property
    def splits(self) -> list[str]:
        """Split names in generation order (train first)."""
        return list(self.manifest.get("split_order", self.manifest["splits"]))

    def _open(self) -> h5py.File:
        try:
            return h5py.File(self.path, "r")
        except OSError as error:
            raise DatasetFileError(f"{self.path}: not a readable HDF5 file (corrupt or truncated?): {error}") from error

    def _check_root(self, store: h5py.File) -> dict:
        def attribute(key):
            value = store.attrs.get(key)
            value = value.item() if isinstance(value, np.generic) else value
            return value.decode() if isinstance(value, bytes) else value

        if attribute("lfo_format") != FORMAT_NAME:
            raise DatasetFileError(
                f"{self.path}: not an lfo reacher video store (attribute 'lfo_format' is "
                f"{attribute('lfo_format')!r}, expected {FORMAT_NAME!r})"
            )
        if attribute("format_version") != FORMAT_VERSION:
            raise DatasetFileError(
                f"{self.path}: format_version {attribute('format_version')!r}, this lfo reads {FORMAT_VERSION}; regenerate it"
            )
        attrs = store.attrs
        if not attribute("complete"):
            raise DatasetFileError(f"{self.path}: incomplete (interrupted write: no 'complete' attribute); delete it")
        try:
            manifest = json.loads(attrs["manifest"])
            manifest["splits"], manifest["config"]
        except (KeyError, TypeError, ValueError) as error:
            raise DatasetFileError(f"{self.path}: missing or unreadable 'manifest' attribute ({error})") from error
        return manifest

    def _check_split(self, store: h5py.File, split: str) -> None:
        if split not in store:
            raise DatasetFileError(f"{self.path}: manifest lists split {split!r} but the file has no such group")
        group = store[split]
        for key in _FRAME_KEYS + _VIDEO_KEYS + ("tasks",):
            if key not in group:
                raise DatasetFileError(f"{self.path}: split {split!r} has no dataset {key!r}")
        expected = self.manifest["splits"][split]
        n_frames = {key: group[key].shape[0] for key in _FRAME_KEYS}
        n_videos = {key: group[key].shape[0] for key in _VIDEO_KEYS}
        if set(n_frames.values()) != {expected["n_frames"]} or set(n_videos.values()) != {expected["n_videos"]}:
            raise DatasetFileError(
                f"{self.path}: split {split!r} has {n_frames} frames and {n_videos} videos per dataset, "
                f"the manifest says {expected['n_frames']} frames and {expected['n_videos']} videos"
            )
        if int(np.sum(group["video_length"][()])) != expected["n_frames"]:
            raise DatasetFileError(f"{self.path}: split {split!r}: video lengths do not add up to its frame count")

    def _require_split(self, split: str) -> None:
        if split not in self.manifest["splits"]:
            raise KeyError(f"{self.path}: no split {split!r} (has {self.splits})")

    def tasks(self, split: str) -> dict[int, tuple[int, ...]]:
        """task_id -> sorted tuple of goal colour ids."""
        self._require_split(split)
        with self._open() as store:
            table = store[split]["tasks"][()]
        return {task_id: tuple(int(c) for c in row) for task_id, row in enumerate(table)}

    def __len__(self) -> int:
        return sum(s["n_videos"] for s in self.manifest["splits"].values())

    def n_videos(self, split: str) -> int:
        self._require_split(split)
        return self.manifest["splits"][split]["n_videos"]

    def load(self, split: str) -> list[Video]:
        """Every video of a split, in memory (the videos are views into one array per key)."""
        self._require_split(split)
        with self._open() as store:
            group = store[split]
            arrays = {}
            for key in _FRAME_KEYS + _VIDEO_KEYS:
                try:
                    arrays[key] = group[key][()]
                except (OSError, ValueError, RuntimeError) as error:
                    raise DatasetFileError(f"{self.path}: cannot read {split}/{key} (corrupt?): {error}") from error
        videos = []
        for i, (start, length) in enumerate(zip(arrays["video_start"], arrays["video_length"])):
            rows = slice(int(start), int(start + length))
            videos.append(Video(
                frames=arrays["frames"][rows], labels=arrays["labels"][rows], states=arrays["states"][rows],
                actions=arrays["actions"][rows], task_id=int(arrays["task_id"][i]),
                colors=arrays["colors"][i], goal_sequence=arrays["goal_sequence"][i],
            ))
        return videos

    def __repr__(self) -> str:
        counts = ", ".join(f"{s}: {v['n_videos']}" for s, v in self.manifest["splits"].items())
        return f"VideoStore({str(self.path)!r}, preset {self.manifest['preset']}, videos {{{counts}}})"


def main(argv=None) -> None:
    """``python -m lfo.data.reacher_videos --preset A --data-dir data [--set videos_per_task=4]``:
    generate (or find) a dataset and print its summary."""
    import argparse

    parser = argparse.ArgumentParser(description="Generate or inspect a reacher video dataset.")
    parser.add_argument("--preset", default="A", choices=sorted(PRESETS))
    parser.add_argument("--data-dir", default="data")
    parser.add_argument("--workers", type=int, default=None)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=JSON",
                        help="override a preset key, e.g. --set videos_per_task=4 --set colors=[0,1,2,3]")
    args = parser.parse_args(argv)
    preset_cfg = {"preset": args.preset}
    for item in args.set:
        key, _, value = item.partition("=")
        preset_cfg[key] = json.loads(value)
    store = VideoStore(ensure_dataset(preset_cfg, args.data_dir, n_workers=args.workers))
    print(store)
    print(json.dumps(store.manifest["splits"], indent=2, sort_keys=True))


if __name__ == "__main__":
    main()
