defaults:
  - model_checkpoint
  - progress_bar
  - _self_
