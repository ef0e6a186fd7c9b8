# @package _global_
# The paper's method with Table I panel A's meta-learning column as the localizer (beyond the
# paper), four seeds:
#   python train.py experiment=table2_meta_clips
# On top of experiment=table2_classifier_clips: the clips are localized by head-only second-order
# MAML (600 iterations from the 10 000-step classifier, as experiment=table1_a's column was until
# the twenty-third session, which trains it to 1 200;
# tested with one view, the one the clips are localized with), its best checkpoint by validation.
# PPO as table2_classifier_clips': two restarts kept by learned return, with the entropy bonus,
# the choice made at 2e5 of the 3e5 steps (5e5 steps per policy).
# Those clips are nearly as clean as the ground truth: 0.5 % of wrong-step clips and 1.5 % ending
# outside the completion radius, against 4.7 % and 7 % for the classifier's (docs/results.md,
# Table II, fourteenth session). With them, two restarts against one (3e5 steps) gave 0.73 / 0.39
# per subtask and 0.30 on the whole task against 0.64 / 0.30 / 0.16, four seeds; the learned
# return kept the better run in all 8 choices, and at 2e5 steps it already made the same choices
# (fifteenth session; seed 0 run so gave the same numbers).
defaults:
  - table2_classifier_clips
  - _self_

task_name: table2_meta_clips

suite:
  name: table2_meta_clips
  ppo_restart_select_at: 200000
  columns:
    localizer:
      - model=maml_cnn3d_head
      - data=reacher
      - data.augment=true
      - data.max_pairs_per_task=20
      - "model.init_from={localizer_classifier}/checkpoints/last.ckpt"
      - trainer.max_steps=600
      - trainer.val_check_interval=100
  clips_localizer: localizer
  clips_checkpoint: best
  report:
    localizer: [test/miou_same_task, test/miou_unseen_task]
    localizer_classifier: null
  extra_overrides:
    # the classifier only starts the localizer here: not tested
    localizer_classifier: [trainer.max_steps=10000]
