# @package _global_
# Table I, panel B (REFERENCE §1): reacher, 3-step tasks over 6 colours with a distractor; 6 unseen
# colours. Runs the classifier column, then the meta-learning column initialised from the
# classifier's weights (head excluded), as the original did.
#   python train.py experiment=table1_b
defaults:
  - override /data: reacher

task_name: table1_b
data:
  # beyond the paper: random rotations/mirrors of the training videos (docs/results.md)
  augment: true
  preset: b
  # beyond the paper: a second validation set (val_unseen/*) of tasks over colours no split of
  # preset b uses, to see the unseen row's failure without a test video (docs/results.md)
  unseen_val_colors: [12, 13, 14, 15, 16, 17]
  unseen_val_videos_per_task: 6

suite:
  name: table1_b
  kind: table1
  # true: columns whose folder holds a metrics.json are read back, not retrained
  resume: false
  # run only these columns (null: all); the others are read back when finished
  only: null
  # several seeds, e.g. [0,1,2]: both columns once per seed (seed_<s>/), and the means ± std
  seeds: null
  panel: b
  results_doc: ${paths.root_dir}/docs/results.md
  columns:
    # the original's 10 000 steps, as on panel A: at 16 videos per combination, validation mIoU 0.30
    # at 1 500 steps, 0.41 at 10 000; test 0.31 / 0.30 -> 0.43 / 0.37 (docs/results.md, panel B, tenth session)
    classifier: [model=classifier, trainer.max_steps=10000, trainer.val_check_interval=500]
    # as table1_a's: only the head adapts, second order (ninth session, from a 1 500-step
    # classifier: 0.417 / 0.385 against first order's 0.254 / 0.258 at 300; docs/results.md)
    meta_learning:
      - model=maml_cnn3d_head
      - "model.init_from={classifier}/checkpoints/last.ckpt"
      # 600: validation was still rising at 299 in the tenth session (0.677) and reached 0.736 at
      # 599 (eleventh session); resumed to 1 200 it peaked at 800 (0.749), for +0.011 / -0.001 on
      # the test (docs/results.md, panel B, fourteenth session), so 600 was kept
      - trainer.max_steps=600
      - trainer.val_check_interval=50
      # beyond the paper: one view, or the average over the 8 symmetries of the image plane,
      # whichever is better on validation (8 against 1: panel A seed 2 0.802 / 0.767, seed 0
      # 0.819 / 0.822; panel B 0.752 / 0.736; docs/results.md, eleventh session)
      - model.eval_symmetries=auto
