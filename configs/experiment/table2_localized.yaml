# @package _global_
# The paper's method (rewards from localized clips) with everything that helped it, beside
# ground-truth clips with the same help, at the paper's PPO budget (beyond the paper):
#   python train.py experiment=table2_localized
# On top of experiment=table2_beyond's reward recipe: a longer localizer (1 100 first-order MAML
# iterations, Table I's best MAML at the time), localized clips cut 24 frames short where they end at a predicted
# boundary (the localizer ends steps late, while the arm rests at its goal), the behavioural-cloning
# warm start, and subtask 1's episodes starting at rest on subtask 0's target, where its clips and
# the chained task start.
# docs/results.md (Table II, fourth and fifth sessions) measures the recipe as a whole; of its
# pieces only subtask 1's start was measured on its own.
defaults:
  - table2_beyond
  - _self_

task_name: table2_localized

suite:
  name: table2_localized
  ppo_steps: 1000000
  # only the two sources with the full help (null drops an inherited column or source)
  sources:
    gt_reward: null
    gt_segmentation: null
    single_demo: null
    unsegmented: null
  columns:
    gt_segmentation: null
    single_demo: null
    unsegmented: null
  whole_task_column: localizer_clips
  report:
    localizer: [test/miou_same_task, test/miou_unseen_task]
    localizer_clips: [val/pair_acc, val/spearman_own, val/spearman_other]
    gt_segmentation: null
    single_demo: null
    unsegmented: null
    gt_segmentation_bc: [val/pair_acc, val/spearman_own, ppo/whole_task_success]
  # table2_beyond's reward recipe, then the help
  extra_overrides:
    localizer: [trainer.max_steps=1100]
    gt_segmentation: null
    single_demo: null
    unsegmented: null
    localizer_clips: [model.order_head=difference, model.ensemble=3, data.off_demo_frames=4000,
                      data.near_pair_fraction=0.5, data.localizer_boundary_trim=24,
                      callbacks.ppo_evaluation.behavior_cloning=true, callbacks.ppo_evaluation.ppo.bc_epochs=200,
                      callbacks.ppo_evaluation.ppo.subtask_start=previous_target]
    gt_segmentation_bc: [model.order_head=difference, model.ensemble=3, data.off_demo_frames=4000,
                         data.near_pair_fraction=0.5, callbacks.ppo_evaluation.chain_trials=300,
                         callbacks.ppo_evaluation.ppo.subtask_start=previous_target]
