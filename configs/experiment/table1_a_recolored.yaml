# @package _global_
# Table I, panel A with target recolouring in the meta-learning column (beyond the paper):
#   python train.py experiment=table1_a_recolored
# experiment=table1_a, but half of MAML's training episodes give each target colour a hue of its own
# (data.recolor_targets=0.5, lfo/data/target_recoloring.py), drawn 20 degrees or more apart and
# never within 10 degrees of a test or validation colour, so that training shows close hues. On
# seed 0 it lifted the unseen row from 0.619 to 0.714 (two green-green tasks from 0.45 to 0.66-0.67)
# and cost the same-task row 0.855 -> 0.824; validation saw the same trade (docs/results.md,
# Table I panel A, twenty-second session). The classifier column is table1_a's: its labels are
# colours, which a recolouring would change.
defaults:
  - table1_a
  - _self_

task_name: table1_a_recolored

suite:
  name: table1_a_recolored
  extra_overrides:
    meta_learning: [data.recolor_targets=0.5]
