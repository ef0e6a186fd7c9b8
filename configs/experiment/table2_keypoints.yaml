# @package _global_
# Table II with every reward source on the seventeenth and eighteenth sessions' recipe (beyond the paper), four
# seeds:
#   python train.py experiment=table2_keypoints
# On top of experiment=table2_meta_clips (clips localized by head-only MAML, the same seeds, two PPO
# restarts kept by learned return): g reads positions (model.embedder=keypoints), the learned
# reward pays a joint-speed cost (ppo.joint_speed_cost=0.002, sixteenth session), both restarts
# train to 3e5 steps (6e5 per policy), and the paper's five reward sources are all back, each with
# the same g recipe and the same PPO. With that recipe (two restarts on both subtasks) the
# localized clips gave 0.96 / 0.95 per subtask and 0.91 on the whole task, four seeds of separate
# runs (docs/results.md, Table II, eighteenth session); seed 0 as one command: 0.937 / 0.990 and
# 0.933 (twenty-sixth session).
defaults:
  - table2_meta_clips
  - _self_

task_name: table2_keypoints

suite:
  name: table2_keypoints
  ppo_restart_select_at: 0
  # g, then PPO: the same for every learned-reward column (the boundary trim acts on localized
  # clips only: the other sources have no predicted boundaries)
  reward_recipe: [model.order_head=difference, model.ensemble=3, data.off_demo_frames=4000,
                  data.near_pair_fraction=0.5, data.localizer_boundary_trim=24, model.embedder=keypoints,
                  callbacks.ppo_evaluation.behavior_cloning=true, callbacks.ppo_evaluation.ppo.bc_epochs=200,
                  callbacks.ppo_evaluation.ppo.subtask_start=previous_target,
                  "callbacks.ppo_evaluation.ppo.restarts=${suite.ppo_restarts}",
                  "callbacks.ppo_evaluation.ppo.restart_select_at=${suite.ppo_restart_select_at}",
                  callbacks.ppo_evaluation.ppo.ent_coef=0.01, callbacks.ppo_evaluation.ppo.joint_speed_cost=0.002]
  sources:
    gt_reward: {column: gt_segmentation, prefix: ppo_gt}
    gt_segmentation: {column: gt_segmentation, prefix: ppo}
    single_demo: {column: single_demo, prefix: ppo}
    unsegmented: {column: unsegmented, prefix: ppo}
    # gt_segmentation has the warm start here
    gt_segmentation_bc: null
  # experiment=table2's columns, which table2_localized dropped
  columns:
    gt_segmentation:
      - model=reward_pairwise
      - data=reward_clips
      - data.clip_source=gt
      - "callbacks=[default,ppo_evaluation]"
      - callbacks.ppo_evaluation.gt_reward=true
      - trainer.max_steps=1500
      - callbacks.ppo_evaluation.ppo.total_timesteps=${suite.ppo_steps}
      - callbacks.ppo_evaluation.ppo.normalize_reward=${suite.ppo_normalize_reward}
      - callbacks.ppo_evaluation.ppo.curve_every=${suite.ppo_curve_every}
    single_demo:
      - model=reward_pairwise
      - data=reward_clips
      - data.clip_source=single_demo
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
    gt_segmentation_bc: null
  report:
    localizer_clips: [val/pair_acc, val/spearman_own, val/spearman_other]
    gt_segmentation: [val/pair_acc, val/spearman_own, val/spearman_other]
    single_demo: [val/spearman_own, val/spearman_other]
    unsegmented: [val/pair_acc, val/spearman_own, val/spearman_other]
    gt_segmentation_bc: null
  extra_overrides:
    localizer_clips: ${suite.reward_recipe}
    gt_segmentation: ${suite.reward_recipe}
    single_demo: ${suite.reward_recipe}
    unsegmented: ${suite.reward_recipe}
    gt_segmentation_bc: null
