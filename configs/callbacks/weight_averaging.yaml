# Beyond the paper: validate, checkpoint and test an exponential moving average of the weights
# (lfo/callbacks/weight_averaging.py); the optimizer still steps the raw weights, which checkpoints
# keep for resuming. decay 0.99 averages over about the last 100 steps. On table1_a_recolored's MAML
# column it was level with the raw weights over two paired seeds (test 0.844 / 0.711 against 0.850 /
# 0.704; docs/results.md, Table I panel A, twenty-eighth and twenty-ninth sessions), so it is off there.
# Use: python train.py "callbacks=[default,weight_averaging]"
weight_averaging:
  _target_: lfo.callbacks.weight_averaging.NetWeightAveraging
  decay: 0.99
  # null: average from the first step; n: from step n on
  update_starting_at_step: null
