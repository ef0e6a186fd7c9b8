# Offline unless you have logged in and set logger.wandb.offline=false.
wandb:
  _target_: lightning.pytorch.loggers.WandbLogger
  project: lfo
  name: ${task_name}
  save_dir: ${paths.output_dir}
  offline: true
  log_model: false
  tags: ${tags}
