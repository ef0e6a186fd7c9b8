# @package _global_
# Table I, panel C (REFERENCE §1): reacher, 2-step tasks over 36 colours; 36 unseen colours, a
# bad (under-damped) reaching policy and a three-joint arm. Runs the classifier column, then the
# meta-learning column initialised from the classifier's weights (head excluded), as the
# original did.
#   python train.py experiment=table1_c
defaults:
  - override /data: reacher

task_name: table1_c
# preset c's 3 videos per task leave no training video for a validation split of its own, so
# validation falls back to the held-out same-task test videos (as the original did): no checkpoint is
# chosen on them, each column is tested on its last weights. The decoding and the views that
# model.decoding=auto and model.eval_symmetries=auto choose are still chosen on them: the same-task
# row is not a clean held-out number
checkpoint_monitor: null
data:
  # beyond the paper: random rotations/mirrors of the training videos (docs/results.md)
  augment: true
  preset: c
  # both ordered pairs of each task's 2 held-out videos (108 pairs, the same-task test's 54 tasks):
  # validation only draws the curve and makes the auto choices. At 1 pair per task (54) seed 1 chose
  # one view over eight by 0.679 to 0.676; at 2, eight by 0.700 to 0.670 (docs/results.md, panel C,
  # thirty-sixth session)
  val_max_pairs_per_task: 2

suite:
  name: table1_c
  kind: table1
  # true: columns whose folder holds a metrics.json are read back, not retrained
  resume: false
  # run only these columns (null: all); the others are read back when finished
  only: null
  # several seeds, e.g. [0,1,2]: both columns once per seed (seed_<s>/), and the means ± std
  seeds: null
  panel: c
  results_doc: ${paths.root_dir}/docs/results.md
  columns:
    # the original's 10 000 steps, as on panel A: validation mIoU 0.41 at 1 500 steps, 0.62 at 10 000;
    # test 0.42 / 0.40 / 0.60 / 0.39 -> 0.63 / 0.61 / 0.56 / 0.57 (docs/results.md, panel C, tenth session)
    classifier: [model=classifier, trainer.max_steps=10000, trainer.val_check_interval=500]
    # as table1_a's: only the head adapts, second order (ninth session, from a 1 500-step
    # classifier: 0.445 / 0.405 / 0.619 / 0.394 against first order's 0.402 / 0.378 / 0.488 /
    # 0.364 at 300; docs/results.md)
    meta_learning:
      - model=maml_cnn3d_head
      - "model.init_from={classifier}/checkpoints/last.ckpt"
      # 1 200 (fixed before the run): validation was still rising at 300 (0.640), peaked at 1 000
      # (0.684) and is noisy (0.651 at 1 200); with 8 views the test is +0.02 / +0.03 / -0.07 / +0.02
      # over 300, the bad-policy arm lower (docs/results.md, panel C, thirty-fifth session)
      - trainer.max_steps=1200
      - trainer.val_check_interval=100
      # beyond the paper: one view or the average over the 8 symmetries of the image plane,
      # whichever is better on validation, as on panels A and B (8 against 1 at 1 200: 0.741 / 0.651)
      - model.eval_symmetries=auto
