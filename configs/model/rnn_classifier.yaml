# @package _global_
# The ActivityNet baseline of panel D ("RNN classifier", paper §V): the GRU network of
# reptile_gru trained as a plain classifier over the meta-train activities (global ids), then,
# head removed, each target snippet takes the label of the nearest demo snippet (Euclidean, in
# the GRU's hidden space). `python train.py model=rnn_classifier data=activitynet`.
model:
  _target_: lfo.models.classifier_module.ClassifierLocalizer
  net:
    name: gru
    input_dim: 500
    # null: the number of meta-train classes, read from the datamodule (n_train_classes)
    n_way: null
    fc_dim: 256
    hidden_dim: 256
    num_layers: 1
    bidirectional: false
    dropout: 0.0
  lr: 1.0e-3
  weight_decay: 0.0
  init_from: null
  decoding: viterbi
  switch_penalty: 2.0
  median_window: 5

# each training batch is one sequence of data.segments_per_sequence labelled segments
data:
  train_sampling: snippets
