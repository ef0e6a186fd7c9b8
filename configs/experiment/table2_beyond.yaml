# @package _global_
# Table II with our reward recipe (beyond the paper), everything else as in experiment=table2:
#   python train.py experiment=table2_beyond
# Every learned-reward column (so single-demo and unsegmented get the same help) trains an ensemble
# of 3 g's with the difference head on the paper's pairs plus near pairs and off-demo frames; the
# reward keeps the paper's progress form. docs/results.md says how each piece was chosen.
defaults:
  - table2
  - _self_

task_name: table2_beyond

suite:
  name: table2_beyond
  reward_recipe:
    - model.order_head=difference
    - model.ensemble=3
    - data.off_demo_frames=4000
    - data.near_pair_fraction=0.5
  # appended to those columns' own overrides
  extra_overrides:
    gt_segmentation: ${suite.reward_recipe}
    localizer_clips: ${suite.reward_recipe}
    single_demo: ${suite.reward_recipe}
    unsegmented: ${suite.reward_recipe}
    # + the chained whole task of the warm-started policies
    gt_segmentation_bc: [model.order_head=difference, model.ensemble=3, data.off_demo_frames=4000,
                         data.near_pair_fraction=0.5, callbacks.ppo_evaluation.chain_trials=300]
