# @package _global_
# `python eval.py ckpt_path=<checkpoint> data=<preset>`: the evaluation protocol on a trained model.
defaults:
  - _self_
  - data: reacher
  - logger: csv
  - trainer: default
  - paths: default
  - hydra: default

task_name: eval
tags: []
seed: 0
ckpt_path: ???
