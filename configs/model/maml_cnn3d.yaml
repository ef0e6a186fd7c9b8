# The paper's reacher meta-learner (Table I, "meta-learning"): the 3D CNN of REFERENCE §3 wrapped
# in learn2learn's MAML. Inner loop: 3 full-batch SGD steps (alpha 0.005) on the demo snippets,
# second order; outer Adam 1e-4 on the target snippets' loss; the meta-batch is data.meta_batch_size
# episodes (4 in the original). BatchNorm normalises each video by its own snippets, always.
# The original started from the classifier checkpoint at step 2 000: model.init_from=<ckpt>
# (weights only, head excluded).
_target_: lfo.models.meta_localizer_module.MetaLocalizer
net:
  name: cnn3d
  # batch (the original: each video normalised by its own snippets) | group | instance (running:
  # refused, adaptation always normalises with the batch's statistics)
  norm: batch
  # output channels of the three conv blocks (the original: [8, 16, 16]; beyond it, wider first
  # blocks, lfo/models/components/cnn3d.py); a MAML run from init_from needs the classifier's
  channels: [8, 16, 16]
  # null: goals per task, read from the datamodule (n_way) at setup and stored in the checkpoint
  n_way: null
algorithm: maml
inner_lr: 0.005
inner_steps: 3
first_order: false
# all: adapt every weight (the original) | head: adapt only the head on the backbone's features
# (ANIL; the outer step still trains everything; ~5x cheaper per iteration on the CPU)
inner_params: all
# evaluation adapts on the demo with this many steps (null: inner_steps)
eval_inner_steps: null
# beyond the paper: every adaptation to a demo (validation, test, lfo.localize, localized clips)
# adapts once per symmetry of the image plane (1..8: quarter turns, then mirrored), demo and target
# turned alike, and averages the target's probabilities; n times the evaluation cost. 8 against 1 on
# validation: panel A seed 0 0.819 / 0.822, seed 2 0.802 / 0.767, panel B 0.752 / 0.736
# (docs/results.md, eleventh session). auto: the count of eval_symmetries_grid with the best mIoU
# on the validation episodes, chosen at test time (one view before; outside a test run, e.g.
# lfo.localize on the checkpoint, also one view). 1: the original
eval_symmetries: 1
eval_symmetries_grid: [1, 8]
reptile_inner_optimizer: sgd  # unused by MAML
lr: 1.0e-4
weight_decay: 0.0
# null: off; else a target snippet whose max class probability is below it is labelled -1;
# auto: the grid threshold of best mIoU ("none" a class) on the validation none-of-the-above episodes
# (data.none_test), chosen at test start. Test sets with -1 ground truth also get a sweep over the
# grid (test/none_f1@50_<set>, results/none_threshold_sweep.csv)
none_threshold: null
none_threshold_grid: [0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.99]
init_from: null
# temporal decoding behind the *_smoothed metrics: viterbi | median | argmax | segments (each step
# one contiguous run: what a reacher target video is; not for "none" stretches or repeated steps);
# auto: the one of decoding_grid with the best smoothed mIoU on the validation episodes, chosen at
# test start (test/val_miou_smoothed_<decoding>: the scores, test/decoding_chosen_<decoding>: the
# choice; Viterbi until then). Those episodes have no "none" snippets: with none_threshold on, keep
# segments out of the grid. The choice is not stored in checkpoints: elsewhere, name a decoding
decoding: viterbi
decoding_grid: [viterbi, median, segments]
# Viterbi switch penalty (log units); auto: the grid value of best smoothed mIoU on the validation
# episodes, chosen at test start (test/viterbi_penalty; 2.0 until then, e.g. for val/miou_smoothed)
switch_penalty: auto
switch_penalty_grid: [0.0, 0.5, 1.0, 2.0, 4.0, 8.0]
median_window: 5
