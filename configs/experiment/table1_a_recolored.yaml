# @package _global_
# Table I, panel A with target recolouring in the meta-learning column (beyond the paper):
#   python train.py experiment=table1_a_recolored
# experiment=table1_a, but half of MAML's training episodes give each target colour a hue of its own
# (data.recolor_targets=0.5, lfo/data/target_recoloring.py), drawn 20 degrees or more apart and
# never within 10 degrees of a test or validation colour, so that training shows close hues, and
# 1 200 iterations, where table1_a stops at 600. At 600 iterations, on seeds 0 and 1, it lifted the
# unseen row from 0.581 to 0.686 and cost the same-task row 0.838 -> 0.822 (twenty-second
# session). The best validation mIoU rose from 600 to 1 200 on both seeds (0.816 -> 0.850,
# 0.880 -> 0.897), so the column runs 1 200 (docs/results.md, Table I panel A, twenty-third
# session). The classifier column is table1_a's: its labels are colours, which a recolouring would
# change.
defaults:
  - table1_a
  - _self_

task_name: table1_a_recolored

suite:
  name: table1_a_recolored
  extra_overrides:
    meta_learning: [data.recolor_targets=0.5, trainer.max_steps=1200]
