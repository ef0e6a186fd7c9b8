# Head-only MAML on the paper's 3D CNN (beyond the paper): the inner loop adapts only the head on
# the backbone's features, 5 SGD steps at 0.05, second order through them; the outer step still
# trains every weight. From the 10 000-step classifier (model.init_from=<ckpt>), validation mIoU
# rose 0.724 -> 0.81 within 100 iterations (docs/results.md, Table I panel A, ninth session).
# The meta-learning column of every Table I panel, and experiment=table2_meta_clips' localizer.
defaults:
  - maml_cnn3d
  - _self_

inner_params: head
first_order: false
inner_lr: 0.05
inner_steps: 5
# the smoothed column's decoding, chosen on validation (segments won on every panel: A 0.878,
# B 0.885, C 0.740, against Viterbi 0.846 / 0.804 / 0.654; docs/results.md, Table I)
decoding: auto
