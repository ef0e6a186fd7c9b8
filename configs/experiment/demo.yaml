# @package _global_
# `make demo`: Table I panel A on a reduced preset A, end to end on a 2-core CPU.
# Generates the videos (cached in ${paths.data_dir}), trains the classifier baseline, meta-trains
# MAML (head-only inner loop) from the classifier's weights, evaluates both on same-task and
# unseen-task pairs and prints the table beside the paper's numbers. Results stay in the run folder (not docs/).
defaults:
  - override /data: reacher

task_name: demo
data:
  # beyond the paper: random rotations/mirrors of the training videos (docs/results.md)
  augment: true
  preset: a
  videos_per_task: 20
  dataset_overrides:
    unseen_videos_per_task: 10
  # the protocol's 3 repeats, on at most 20 ordered pairs per task (the paper: 100)
  max_pairs_per_task: 20

suite:
  name: demo
  kind: table1
  # true: columns whose folder holds a metrics.json are read back, not retrained
  resume: false
  # run only these columns (null: all); the others are read back when finished
  only: null
  # several seeds, e.g. [0,1,2]: both columns once per seed (seed_<s>/), and the means ± std
  seeds: null
  panel: a
  results_dir: ${paths.output_dir}
  columns:
    classifier: [model=classifier, trainer.max_steps=300, trainer.val_check_interval=100]
    meta_learning:
      - model=maml_cnn3d
      - "model.init_from={classifier}/checkpoints/last.ckpt"
      # adapt only the head on the demo (second order, ~1/6 of full MAML's cost), so that the
      # whole demo fits in minutes on 2 cores (table1_a adapts only the head too, with 5 inner steps at
      # 0.05 and 1 200 iterations: model=maml_cnn3d_head); the paper's MAML over every weight is this
      # model without model.inner_params=head
      - model.inner_params=head
      - trainer.max_steps=150
      - trainer.val_check_interval=50
