# @package _global_
# Table I, panel A (REFERENCE §1): reacher, 2-step tasks over 4 colours; same task and 4 unseen
# colours. Runs the classifier column, then the meta-learning column initialised from the
# classifier's weights (head excluded), as the original did.
#   python train.py experiment=table1_a
defaults:
  - override /data: reacher

task_name: table1_a
data:
  # beyond the paper: random rotations/mirrors of the training videos (docs/results.md)
  augment: true
  preset: a
  # beyond the paper: a second validation set (val_unseen/*) of tasks over colours no split of
  # preset a uses, to see the unseen row's failure without a test video (docs/results.md)
  unseen_val_colors: [8, 9, 10, 11]

suite:
  name: table1_a
  kind: table1
  # true: columns whose folder holds a metrics.json are read back, not retrained
  resume: false
  # run only these columns (null: all); the others are read back when finished
  only: null
  # several seeds, e.g. [0,1,2]: both columns once per seed (seed_<s>/), and the means ± std
  seeds: null
  panel: a
  results_doc: ${paths.root_dir}/docs/results.md
  columns:
    # the original's 10 000 steps: validation mIoU rose all the way (0.415 at 1 500, 0.679 at 6 000,
    # 0.725 at 10 000; docs/results.md, Table I panel A, eighth session)
    classifier: [model=classifier, trainer.max_steps=10000, trainer.val_check_interval=500]
    # beyond the original: only the head adapts (configs/model/maml_cnn3d_head.yaml), on the
    # 10 000-step classifier's features. 1 200 iterations, validated every 100: the best validation
    # rose from 300 to 600 on seeds 3 and 2 (0.865 against 0.796; 0.802 against 0.767; thirteenth
    # session) and from 600 to 1 200 on seeds 0 and 1 (0.808 -> 0.846, 0.896 -> 0.900; the same-task
    # test 0.855 -> 0.888, 0.821 -> 0.885; docs/results.md, Table I panel A, twenty-third session)
    meta_learning:
      - model=maml_cnn3d_head
      - "model.init_from={classifier}/checkpoints/last.ckpt"
      - trainer.max_steps=1200
      - trainer.val_check_interval=100
      # beyond the paper: one view, or the average over the 8 symmetries of the image plane,
      # whichever is better on validation (8 against 1: panel A seed 2 0.802 / 0.767, seed 0
      # 0.819 / 0.822; panel B 0.752 / 0.736; docs/results.md, eleventh session)
      - model.eval_symmetries=auto
