# The paper's ActivityNet meta-learner (panel D, "RNN Reptile"): the GRU network of REFERENCE §3
# meta-trained with first-order Reptile (lfo.meta.reptile_adapt), which needs no second
# derivatives through time. Use with data=activitynet or data=activitynet_synthetic.
_target_: lfo.models.meta_localizer_module.MetaLocalizer
net:
  name: gru
  input_dim: 500
  n_way: ${data.n_way}
  fc_dim: 256
  hidden_dim: 256
  num_layers: 1
  bidirectional: false
  dropout: 0.0
algorithm: reptile
# inner loop: a few full-batch steps on the whole episode (training) or the demo (evaluation)
reptile_inner_optimizer: sgd
inner_lr: 0.05
inner_steps: 5
eval_inner_steps: 10
# outer Adam on the Reptile direction theta - mean(theta_adapted)
lr: 1.0e-3
weight_decay: 0.0
# the paper: same activities in demo and target, so no "none of the above"
none_threshold: null
init_from: null
decoding: viterbi
# what decoding=auto chooses from; no segments: ActivityNet videos repeat steps and have background
decoding_grid: [viterbi, median]
