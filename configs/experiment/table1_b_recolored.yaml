# @package _global_
# Table I, panel B with target recolouring in the meta-learning column (beyond the paper):
#   python train.py experiment=table1_b_recolored
# experiment=table1_b, but half of MAML's training episodes give each target colour a hue of its own
# (data.recolor_targets=0.5, lfo/data/target_recoloring.py), as table1_a_recolored does on panel A,
# where it lifted the unseen row (docs/results.md, Table I panel A, twenty-second session).
# Without table1_b's validation set over unused colours: recolouring draws no hue within 10 degrees
# of a held-out colour, and preset b's 6 test colours with those 6 would leave only windows narrower
# than 20 degrees around the 6 training hues, a jittered reshuffle of the training colours. The
# classifier column is table1_b's recipe (without that validation set, which it only reads): its
# labels are colours, which a recolouring would change.
defaults:
  - table1_b
  - _self_

task_name: table1_b_recolored
data:
  unseen_val_colors: null

suite:
  name: table1_b_recolored
  extra_overrides:
    # one DataLoader worker renders the recoloured episodes beside training (the same episodes:
    # each is drawn from (seed, index)); on 2 cores 0.94-1.01 times the time per iteration, three
    # rounds (docs/benchmarks.md, thirty-fourth session): more cores would leave it room
    meta_learning: [data.recolor_targets=0.5, data.num_workers=1]
