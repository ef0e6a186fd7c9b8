model_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: "step_{step:06d}"
  auto_insert_metric_name: false
  # val/miou is logged by every localizer; the reward model overrides this key
  monitor: val/miou
  mode: max
  save_last: true
  save_top_k: 1
