# @package _global_
# A few steps of everything: `python train.py debug=fast`.
trainer:
  max_steps: 3
  val_check_interval: 3
  limit_val_batches: 2
  limit_test_batches: 2
  log_every_n_steps: 1
