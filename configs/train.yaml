# @package _global_
# Entry point of `python train.py`. Order matters: later groups may override earlier ones
# (a model config can set data.train_sampling, an experiment can set anything).
defaults:
  - _self_
  - data: reacher
  - model: classifier
  - callbacks: default
  - logger: csv
  - trainer: default
  - paths: default
  - hydra: default
  - experiment: null
  - debug: null

task_name: train
tags: []
seed: 0
# resume the full training state (optimizer, loops, callbacks) from this checkpoint
ckpt_path: null
train: true
# evaluate after training; "best" when a checkpoint callback tracked a best model, else the last weights
test: true
optimized_metric: null
# an experiment made of several runs (see lfo/suites.py); set by configs/experiment/table*.yaml
suite: null
