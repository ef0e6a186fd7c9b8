"""``PPOEvaluation``: train PPO on the reward model's current rewards and measure the policies.

Runs at the end of reward-model training (``at_train_end``) and/or every ``every_n_epochs``
epochs. For each subtask it trains one PPO policy (:func:`lfo.rl.ppo.train_ppo`) on a frozen copy
of that subtask's learned reward and evaluates ``ppo.eval_episodes`` episodes with the env's
completion rule. Optionally also the ground-truth-reward condition (``gt_reward``) and the
whole task by chaining the subtask policies (``chain_trials``).

Which weights of g: at the end of training, ``reward_weights="best"`` (default) takes the best
checkpoint of the run's ModelCheckpoint (by its monitored validation metric, ``val/pair_acc`` for
``model=reward_pairwise``), so PPO is not at the mercy of where the last step of a noisy,
overfitting training happened to land; ``"last"`` takes the final weights. Every-N-epochs runs
always use the current weights.

Per-subtask PPO settings (``subtask_ppo``, beyond the paper): ``{0: {n_envs: 4, n_steps: 512}}``
trains subtask 0's policies with those settings on top of ``ppo`` and every other subtask with
``ppo`` alone; ``results.json`` records each policy's overrides. The whole task's step limit per
subtask is shared, so ``max_episode_steps`` stays in ``ppo``.

Metrics (into the loggers and ``trainer.callback_metrics``, hence ``metrics.json``):
``ppo/success_rate`` and ``ppo/true_return`` (means over subtasks), per subtask
``ppo/success_rate_subtask_<k>``, ``ppo/true_return_subtask_<k>``, ``ppo/steps_per_s``; with
``gt_reward`` the same under ``ppo_gt/``; with ``chain_trials`` ``ppo/whole_task_success``.
Files: ``<output_dir>/ppo/<tag>/<prefix>_subtask_<k>/`` (prefix ``ppo`` or ``ppo_gt``) with the policy's
``progress.csv``, ``curve.csv``, ``policy.zip`` and ``obs_rms.pkl`` (with restarts, ``restart_<i>/`` and
``restarts.json``),
``<output_dir>/ppo/<tag>/results.json`` (tag = ``epoch_<e>`` or ``final``) and
``<output_dir>/ppo/<tag>/success_curves.png``: every policy's success against PPO steps (the kept
restart's, with restarts), also to a WandbLogger as ``ppo_curves/<tag>``.

Rollout videos (``rollout_videos`` episodes per policy, 0: none; :mod:`lfo.rl.rollouts`):
``<output_dir>/ppo/<tag>/<prefix>_subtask_<k>/rollouts/episode_<i>.{mp4,png,gif}`` and, with
``chain_trials``, one chained whole-task trial in ``<output_dir>/ppo/<tag>/whole_task/rollouts/``;
a WandbLogger gets them under ``ppo_rollouts/<tag>/<prefix>_subtask_<k>`` (and ``.../whole_task``).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

import lightning as L
import torch
from omegaconf import DictConfig, OmegaConf

from lfo import runs
from lfo.errors import LfoInputError
from lfo.plots import log_images, save_figure, success_curve_figure
from lfo.rl.chain import SubtaskPolicy, whole_task_trials
from lfo.rl.ppo import (
    CHAINED_SEED_OFFSET,
    ROLLOUT_SEED_OFFSET,
    PPOSettings,
    demo_subtask_pairs,
    settings_dict,
    subtask_env_factory,
    subtask_target,
    train_ppo,
)
from lfo.rl.rollouts import log_rollouts, record_chained, record_episodes, write_rollouts


class PPOEvaluation(L.Callback):
    def __init__(
        self,
        ppo: dict | None = None,
        every_n_epochs: int = 0,
        at_train_end: bool = True,
        subtasks: list[int] | None = None,
        gt_reward: bool = False,
        behavior_cloning: bool = False,
        chain_trials: int = 0,
        rollout_videos: int = 2,
        reward_weights: str = "best",
        output_dir: str | None = None,
        subtask_ppo: dict | None = None,
    ):
        super().__init__()
        # bad settings fail here, before any training
        self.settings = self._checked_settings("callbacks.ppo_evaluation", dict(ppo) if ppo is not None else None)
        self.subtask_ppo = self._subtask_overrides(subtask_ppo)
        # each subtask's overrides on top of ppo, checked as ppo is
        self._subtask_settings = {k: self._checked_settings(f"callbacks.ppo_evaluation.subtask_ppo.{k}",
                                                            {**dict(ppo or {}), **values})
                                  for k, values in self.subtask_ppo.items()}
        for k, settings in [(None, self.settings), *self._subtask_settings.items()]:
            if settings.eval_episodes < 1:  # the success rate reported is measured on them
                where = "ppo" if k is None else f"subtask_ppo.{k}"
                raise LfoInputError(f"callbacks.ppo_evaluation.{where}.eval_episodes: expected >= 1 (the episodes "
                                    f"the success rate is measured on), got {settings.eval_episodes}")
        if subtasks is not None and (not list(subtasks) or len(set(subtasks)) < len(subtasks)):
            raise LfoInputError(f"callbacks.ppo_evaluation.subtasks: expected null (every subtask) or distinct "
                                f"subtask ids, got {list(subtasks)}")
        if every_n_epochs < 0 or chain_trials < 0 or rollout_videos < 0:
            raise LfoInputError(f"callbacks.ppo_evaluation: every_n_epochs, chain_trials and rollout_videos must be "
                             f">= 0, got {every_n_epochs}, {chain_trials}, {rollout_videos}")
        if reward_weights not in ("best", "last"):
            raise LfoInputError(f"callbacks.ppo_evaluation.reward_weights: expected 'best' or 'last', got {reward_weights!r}")
        if behavior_cloning and self.settings.bc_epochs < 1:
            raise LfoInputError("callbacks.ppo_evaluation.behavior_cloning=true needs ppo.bc_epochs >= 1")
        self.every_n_epochs = int(every_n_epochs)
        self.at_train_end = bool(at_train_end)
        self.subtasks = None if subtasks is None else [int(k) for k in subtasks]
        self.gt_reward = bool(gt_reward)
        self.behavior_cloning = bool(behavior_cloning)
        self.chain_trials = int(chain_trials)
        self.rollout_videos = int(rollout_videos)
        self.reward_weights = reward_weights
        self.output_dir = output_dir
        self.results: dict[str, dict] = {}

    # ---- checks before training ----------------------------------------------------------------
    def on_fit_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if getattr(trainer, "world_size", 1) > 1:
            # PPO runs for hours in rank 0 alone: the other ranks would wait at the next collective
            # past the process group's timeout
            raise LfoInputError(f"callbacks.ppo_evaluation: PPO runs in one process, and this run has {trainer.world_size} "
                                f"(trainer.devices / num_nodes): train the reward model on one device with the callback, "
                                f"or without it (callbacks=default) on several")
        task = self._task(pl_module)
        for k in self._subtasks(task):
            try:
                subtask_target(task, k)  # a subtask id not in the task fails now, not after training
            except ValueError as error:
                raise LfoInputError(f"callbacks.ppo_evaluation.subtasks: {error}") from None
        if self.chain_trials and self._subtasks(task) != list(range(len(task["subtask_colors"]))):
            raise LfoInputError("callbacks.ppo_evaluation.chain_trials needs every subtask (subtasks: null)")
        if self.behavior_cloning:
            for k in self._subtasks(task):
                demo_subtask_pairs(task, k)
        for k in self.subtask_ppo:
            try:
                subtask_target(task, k)
            except ValueError as error:
                raise LfoInputError(f"callbacks.ppo_evaluation.subtask_ppo: {error}") from None

    @staticmethod
    def _subtask_overrides(subtask_ppo: dict | None) -> dict[int, dict]:
        """subtask id -> its PPO overrides, as plain values."""
        if isinstance(subtask_ppo, DictConfig):  # plain values, so that results.json can hold them
            subtask_ppo = OmegaConf.to_container(subtask_ppo, resolve=True)
        overrides = {}
        for key, values in dict(subtask_ppo or {}).items():
            where = f"callbacks.ppo_evaluation.subtask_ppo.{key}"
            if isinstance(key, bool) or not (isinstance(key, int) or (isinstance(key, str) and key.isdigit())):
                raise LfoInputError(f"{where}: expected a subtask id (an integer) as the key")
            if not isinstance(values, Mapping):
                raise LfoInputError(f"{where}: expected a mapping of PPO settings, e.g. {{n_envs: 4}}, got {values!r}")
            k, values = int(key), dict(values)
            if "max_episode_steps" in values:
                raise LfoInputError(f"{where}.max_episode_steps: the chained whole task shares one step limit per "
                                    "subtask; set it in callbacks.ppo_evaluation.ppo")
            overrides[k] = values
        return overrides

    @staticmethod
    def _checked_settings(where: str, values: dict | None) -> PPOSettings:
        """PPO settings, a bad one an input error prefixed with ``where`` (the config key they came from)."""
        try:
            return PPOSettings.from_dict(values)
        except (TypeError, ValueError) as error:
            raise LfoInputError(f"{where}: {error}") from None

    def _settings(self, subtask: int) -> PPOSettings:
        return self._subtask_settings.get(subtask, self.settings)

    @staticmethod
    def _task(pl_module) -> dict:
        task = getattr(pl_module, "task_info", None)
        if not task:
            raise LfoInputError("PPOEvaluation needs a reward model whose task_info was set by the reward DataModule")
        return task

    def _subtasks(self, task: dict) -> list[int]:
        return self.subtasks if self.subtasks is not None else list(range(len(task["subtask_colors"])))

    # ---- when to run ---------------------------------------------------------------------------
    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        # PPO runs in one process (on_fit_start refuses several); kept for a trainer built without that check
        if not trainer.is_global_zero:
            return
        if self.every_n_epochs and (trainer.current_epoch + 1) % self.every_n_epochs == 0:
            metrics = self.run(trainer, pl_module, tag=f"epoch_{trainer.current_epoch}")
            for name, value in metrics.items():
                pl_module.log(name, value, rank_zero_only=True)

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not self.at_train_end or not trainer.is_global_zero:
            return
        reward_model, source = self._final_reward_model(trainer, pl_module)
        metrics = self.run(trainer, reward_model, tag="final", reward_weights=source)
        # self.log is closed in on_train_end: write to the loggers and callback_metrics directly
        for logger in trainer.loggers:
            logger.log_metrics(metrics, step=trainer.global_step)
        trainer.callback_metrics.update({k: torch.tensor(v) for k, v in metrics.items()})

    def _final_reward_model(self, trainer: L.Trainer, pl_module: L.LightningModule) -> tuple[L.LightningModule, str]:
        """The reward model PPO trains on at the end (the best checkpoint's or the final weights)
        and where its weights come from."""
        best = runs.best_checkpoint(trainer)
        if self.reward_weights == "last" or best is None or not Path(best).is_file():
            return pl_module, "last"
        best_model = type(pl_module).load_from_checkpoint(best, map_location=pl_module.device, weights_only=True)
        return best_model, best

    # ---- the work ------------------------------------------------------------------------------
    def _root(self, trainer: L.Trainer, tag: str) -> Path:
        return Path(self.output_dir or trainer.default_root_dir) / "ppo" / tag

    def run(self, trainer: L.Trainer, pl_module, tag: str, reward_weights: str = "current") -> dict[str, float]:
        task = self._task(pl_module)
        root = self._root(trainer, tag)
        was_training = pl_module.training
        metrics: dict[str, float] = {}
        results: dict = {"settings": settings_dict(self.settings), "subtasks": {}, "reward_weights": reward_weights}
        policies, curves = [], {}
        conditions = [("ppo", True)] + ([("ppo_gt", False)] if self.gt_reward else [])
        try:
            for prefix, learned in conditions:
                successes, returns, speeds = [], [], []
                for k in self._subtasks(task):
                    name = f"{prefix}_subtask_{k}"
                    settings = self._settings(k)
                    make_env = subtask_env_factory(task, k, settings.max_episode_steps, start=settings.subtask_start)
                    reward = pl_module.reward(k) if learned else None
                    bc_pairs = demo_subtask_pairs(task, k) if self.behavior_cloning else None
                    run = train_ppo(settings, make_env, reward, root / name, bc_pairs)
                    successes.append(run.evaluation["success_rate"])
                    returns.append(run.evaluation["true_return"])
                    speeds.append(run.steps_per_s)
                    metrics[f"{prefix}/success_rate_subtask_{k}"] = run.evaluation["success_rate"]
                    metrics[f"{prefix}/true_return_subtask_{k}"] = run.evaluation["true_return"]
                    results["subtasks"][name] = {
                        **run.evaluation, "wall_s": run.wall_s, "steps_per_s": run.steps_per_s,
                        "steps": int(run.model.num_timesteps),
                        **({"restarts": run.restarts} if run.restarts else {}),
                        **({"ppo_overrides": self.subtask_ppo[k]} if k in self.subtask_ppo else {}),
                    }
                    curves[name] = run.curve
                    policy = SubtaskPolicy(run.model, run.obs_rms)
                    if self.rollout_videos:
                        rollouts = record_episodes(policy, make_env, self.rollout_videos,
                                                   seed=settings.seed + ROLLOUT_SEED_OFFSET,
                                                   max_steps=settings.max_episode_steps)
                        published = self._publish_rollouts(trainer, tag, name, root, rollouts)
                        results["subtasks"][name]["rollouts"] = published
                    if learned:
                        policies.append(policy)
                metrics[f"{prefix}/success_rate"] = sum(successes) / len(successes)
                metrics[f"{prefix}/true_return"] = sum(returns) / len(returns)
                metrics[f"{prefix}/steps_per_s"] = sum(speeds) / len(speeds)
            if self.chain_trials:
                chained = whole_task_trials(policies, task, self.chain_trials, self.settings.seed,
                                            max_steps_per_subtask=self.settings.max_episode_steps)
                metrics["ppo/whole_task_success"] = chained["success_rate"]
                results["whole_task"] = chained
                if self.rollout_videos:  # the first of the measured trials, filmed
                    rollout = record_chained(policies, task, seed=self.settings.seed + CHAINED_SEED_OFFSET,
                                             max_steps_per_subtask=self.settings.max_episode_steps)
                    chained["rollouts"] = self._publish_rollouts(trainer, tag, "whole_task", root, [rollout])
        finally:
            pl_module.train(was_training)
        results["metrics"] = metrics
        figure = save_figure(success_curve_figure(curves, title=f"PPO success against steps ({tag})"),
                             root / "success_curves.png")
        log_images(trainer.loggers, f"ppo_curves/{tag}", [figure], step=trainer.global_step)
        results["success_curves"] = figure.name
        runs.atomic_write_text(root / "results.json", json.dumps(results, indent=2) + "\n")
        self.results[tag] = results
        return metrics

    @staticmethod
    def _publish_rollouts(trainer: L.Trainer, tag: str, name: str, root: Path, rollouts) -> list[dict]:
        """The rollouts' files under ``<root>/<name>/rollouts``, and to every WandbLogger; returns
        what results.json records of them (paths relative to ``root``)."""
        rollouts = write_rollouts(rollouts, root / name / "rollouts")
        log_rollouts(trainer.loggers, f"ppo_rollouts/{tag}/{name}", rollouts, step=trainer.global_step)
        return [{"video": str(r.paths["mp4"].relative_to(root)), "success": r.success, "steps": r.steps}
                for r in rollouts]
