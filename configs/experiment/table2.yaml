# @package _global_
# Table II (REFERENCE §1, §4): PPO success per subtask for five reward sources, plus the whole two-step
# task by chaining the subtask policies (beyond the paper).
#   python train.py experiment=table2
# Columns, in order: a localizer (classifier, then first-order MAML from it, on preset A with
# augmentation: issue 3's recipe); then one reward-learning run per clip source on new videos of the
# same task (data=reward_clips, seed 1), each ending in PPO via the PPOEvaluation callback. The
# ground-truth-reward condition trains beside the gt-segmentation column (ppo_gt/*).
# Budgets are the 2-core CPU's, not the paper's (1e6 PPO steps, 10 000 MAML iterations): see
# docs/results.md for what each cell cost. `suite.resume=true` continues an interrupted run.
task_name: table2

suite:
  name: table2
  kind: table2
  results_doc: ${paths.root_dir}/docs/results.md
  resume: false
  # run only these columns (null: all); the others are read back when finished
  only: null
  # several seeds, e.g. [0,1,2,3]: every column but the shared ones once per seed (seed_<s>/), and
  # the table of means ± std over the seeds (null: the run's seed)
  seeds: null
  # trained once (the command line's seed) and used by every seed: the localizer is Table I's
  shared_columns: [localizer_classifier, localizer]
  # column -> overrides appended to its own (variants such as experiment=table2_beyond)
  extra_overrides: {}
  n_subtasks: 2
  # PPO steps per policy, per restart where ppo.restarts > 1 (the paper: 1e6; the issue's aim: <= 3e5)
  ppo_steps: 150000
  # reward source -> the column that trained it and the metric prefix of its PPO results
  sources:
    gt_reward: {column: gt_segmentation, prefix: ppo_gt}
    localizer: {column: localizer_clips, prefix: ppo}
    gt_segmentation: {column: gt_segmentation, prefix: ppo}
    single_demo: {column: single_demo, prefix: ppo}
    unsegmented: {column: unsegmented, prefix: ppo}
    # beyond the paper: the gt-segmentation reward with a behavioural-cloning warm start
    gt_segmentation_bc: {column: gt_segmentation_bc, prefix: ppo}
  # the paper's method: rewards from localized clips
  whole_task_column: localizer_clips
  # the column whose checkpoint localizes localizer_clips' clips: its last weights, or best (by
  # its validation, the weights its test used)
  clips_localizer: localizer
  clips_checkpoint: last
  # further metrics printed under the table
  report:
    localizer: [test/miou_same_task, test/miou_unseen_task]
    localizer_clips: [val/pair_acc, val/spearman_own, val/spearman_other]
    gt_segmentation: [val/pair_acc, val/spearman_own, val/spearman_other, ppo/whole_task_success]
    single_demo: [val/spearman_own, val/spearman_other]
    unsegmented: [val/pair_acc, val/spearman_own, val/spearman_other]
  columns:
    localizer_classifier:
      - model=classifier
      - data=reacher
      - data.augment=true
      - trainer.max_steps=1500
      - trainer.val_check_interval=500
      - test=false
    localizer:
      - model=maml_cnn3d
      - data=reacher
      - data.augment=true
      - data.max_pairs_per_task=20
      - model.first_order=true
      - "model.init_from={localizer_classifier}/checkpoints/last.ckpt"
      - trainer.max_steps=300
      - trainer.val_check_interval=100
    gt_segmentation:
      - model=reward_pairwise
      - data=reward_clips
      - data.clip_source=gt
      - "callbacks=[default,ppo_evaluation]"
      - callbacks.ppo_evaluation.gt_reward=true
      - callbacks.ppo_evaluation.chain_trials=300
      - trainer.max_steps=1500
      - callbacks.ppo_evaluation.ppo.total_timesteps=${suite.ppo_steps}
      - callbacks.ppo_evaluation.ppo.normalize_reward=${suite.ppo_normalize_reward}
      - callbacks.ppo_evaluation.ppo.curve_every=${suite.ppo_curve_every}
    localizer_clips:
      - model=reward_pairwise
      - data=reward_clips
      - data.clip_source=localizer
      - "data.localizer_ckpt={${suite.clips_localizer}}/checkpoints/${suite.clips_checkpoint}.ckpt"
      - "callbacks=[default,ppo_evaluation]"
      - callbacks.ppo_evaluation.chain_trials=300
      - trainer.max_steps=1500
      - callbacks.ppo_evaluation.ppo.total_timesteps=${suite.ppo_steps}
      - callbacks.ppo_evaluation.ppo.normalize_reward=${suite.ppo_normalize_reward}
      - callbacks.ppo_evaluation.ppo.curve_every=${suite.ppo_curve_every}
    single_demo:
      - model=reward_pairwise
      - data=reward_clips
      - data.clip_source=single_demo
      # no held-out clips, so no val/pair_acc to choose a checkpoint by: PPO gets the final weights
      - checkpoint_monitor=null
      - "callbacks=[default,ppo_evaluation]"
      - trainer.max_steps=1500
      - callbacks.ppo_evaluation.ppo.total_timesteps=${suite.ppo_steps}
      - callbacks.ppo_evaluation.ppo.normalize_reward=${suite.ppo_normalize_reward}
      - callbacks.ppo_evaluation.ppo.curve_every=${suite.ppo_curve_every}
    unsegmented:
      - model=reward_pairwise
      - data=reward_clips
      - data.clip_source=unsegmented
      - "callbacks=[default,ppo_evaluation]"
      - trainer.max_steps=1500
      - callbacks.ppo_evaluation.ppo.total_timesteps=${suite.ppo_steps}
      - callbacks.ppo_evaluation.ppo.normalize_reward=${suite.ppo_normalize_reward}
      - callbacks.ppo_evaluation.ppo.curve_every=${suite.ppo_curve_every}
    gt_segmentation_bc:
      - model=reward_pairwise
      - data=reward_clips
      - data.clip_source=gt
      - "callbacks=[default,ppo_evaluation]"
      - callbacks.ppo_evaluation.behavior_cloning=true
      - callbacks.ppo_evaluation.ppo.bc_epochs=200
      - trainer.max_steps=1500
      - callbacks.ppo_evaluation.ppo.total_timesteps=${suite.ppo_steps}
      - callbacks.ppo_evaluation.ppo.normalize_reward=${suite.ppo_normalize_reward}
      - callbacks.ppo_evaluation.ppo.curve_every=${suite.ppo_curve_every}
  # beyond the paper (chosen on the gt-segmentation development cell, subtask 0 with an earlier g, by its
  # 50-episode curve evaluations, not the test episodes; docs/results.md, Table II)
  ppo_normalize_reward: true
  # success-vs-steps curve: a 50-episode deterministic evaluation every this many steps
  ppo_curve_every: 50000
