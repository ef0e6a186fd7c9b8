# @package _global_
# Table I, panel A with target recolouring in the meta-learning column (beyond the paper):
#   python train.py experiment=table1_a_recolored
# experiment=table1_a, but half of MAML's training episodes give each target colour a hue of its own
# (data.recolor_targets=0.5, lfo/data/target_recoloring.py), drawn 20 degrees or more apart and
# never within 10 degrees of a test or validation colour, so that training shows close hues. At
# 1 200 iterations, on seeds 0 and 1, it lifted the unseen row from 0.586 to 0.683 and cost the
# same-task row 0.886 -> 0.853; validation saw the same trade (docs/results.md, Table I panel A,
# twenty-second and twenty-third sessions). The classifier column is table1_a's: its labels are
# colours, which a recolouring would change.
defaults:
  - table1_a
  - _self_

task_name: table1_a_recolored

suite:
  name: table1_a_recolored
  extra_overrides:
    # one DataLoader worker renders the recoloured episodes beside training (the same episodes:
    # each is drawn from (seed, index)); on 2 cores 0.94-1.01 times the time per iteration, three
    # rounds (docs/benchmarks.md, thirty-fourth session): more cores would leave it room
    meta_learning: [data.recolor_targets=0.5, data.num_workers=1]
