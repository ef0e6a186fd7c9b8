# @package _global_
# The ninth session's recipe for the paper's method (beyond the paper; since overtaken by
# experiment=table2_meta_clips and experiment=table2_keypoints), four seeds:
#   python train.py experiment=table2_classifier_clips
# On top of experiment=table2_localized: the clips are localized by the 10 000-step classifier
# (nearest demo snippet; Table I's best localizer on the reward task's panel A before head-only
# MAML) instead of 1 100 first-order MAML iterations, and each policy is the better of two PPO
# restarts (by learned return) with an entropy bonus, 3e5 steps each. Ground-truth clips get the
# same PPO. docs/results.md, Table II, eighth and ninth sessions, measured both columns this way
# (the ninth session resumed one classifier to 10 000 steps; this runs it in one go).
defaults:
  - table2_localized
  - _self_

task_name: table2_classifier_clips

suite:
  name: table2_classifier_clips
  seeds: [0, 1, 2, 3]
  # per restart: 6e5 PPO steps per policy in all, which the record reports (the paper: 1e6)
  ppo_steps: 300000
  # PPO runs per policy, the best kept by learned return (ppo.restarts), chosen at this many steps
  # (ppo.restart_select_at; 0: every restart runs to the end, as the ninth session measured)
  ppo_restarts: 2
  ppo_restart_select_at: 0
  columns:
    localizer: null
  # the clips are localized by the classifier column
  clips_localizer: localizer_classifier
  report:
    localizer: null
    localizer_classifier: [test/miou_same_task, test/miou_unseen_task]
  extra_overrides:
    # Table I panel A's classifier column (experiment=table1_a), tested so that its mIoU is reported
    localizer: null
    localizer_classifier: [trainer.max_steps=10000, data.max_pairs_per_task=20, test=true]
    localizer_clips: [model.order_head=difference, model.ensemble=3, data.off_demo_frames=4000,
                      data.near_pair_fraction=0.5, data.localizer_boundary_trim=24,
                      callbacks.ppo_evaluation.behavior_cloning=true, callbacks.ppo_evaluation.ppo.bc_epochs=200,
                      callbacks.ppo_evaluation.ppo.subtask_start=previous_target,
                      "callbacks.ppo_evaluation.ppo.restarts=${suite.ppo_restarts}",
                      "callbacks.ppo_evaluation.ppo.restart_select_at=${suite.ppo_restart_select_at}",
                      callbacks.ppo_evaluation.ppo.ent_coef=0.01]
    gt_segmentation_bc: [model.order_head=difference, model.ensemble=3, data.off_demo_frames=4000,
                         data.near_pair_fraction=0.5, callbacks.ppo_evaluation.chain_trials=300,
                         callbacks.ppo_evaluation.ppo.subtask_start=previous_target,
                         "callbacks.ppo_evaluation.ppo.restarts=${suite.ppo_restarts}",
                         "callbacks.ppo_evaluation.ppo.restart_select_at=${suite.ppo_restart_select_at}",
                         callbacks.ppo_evaluation.ppo.ent_coef=0.01]
