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
# test: the evaluation protocol (test sets); val: the validation episodes (val/* metrics), to choose
# model_overrides such as the decoding or the inner steps without looking at the test sets (there,
# switch_penalty=auto is still the provisional 2.0 and decoding=auto is Viterbi: name them)
split: test
# settings of the checkpoint's module to change for this evaluation (its weights are kept), e.g.
# +model_overrides.none_threshold=auto +model_overrides.switch_penalty=1.0; empty: as trained
model_overrides: {}
