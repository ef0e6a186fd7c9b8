model_checkpoint:
  # Lightning's, keeping its best score when a run folder is moved and resumed (lfo/callbacks/checkpointing.py)
  _target_: lfo.callbacks.checkpointing.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: "step_{step:06d}"
  auto_insert_metric_name: false
  # val/miou is logged by every localizer; a model config logging another key sets the top-level
  # checkpoint_monitor (the reward model logs val/pair_acc, val/spearman_own, val/loss)
  monitor: ${oc.select:checkpoint_monitor,val/miou}
  mode: max
  save_last: true
  save_top_k: 1
  # last.ckpt is always this run's latest weights, which later columns and fine-tuning read: a run
  # resumed from a checkpoint saved in another folder would otherwise write last-v1.ckpt beside it
  enable_version_counter: false
