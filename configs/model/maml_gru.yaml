# Optional: the GRU network meta-trained with MAML (learn2learn). FIRST ORDER by default:
# second-order MAML needs the double backward of the GRU, which the cuDNN kernels lack (an
# error on GPUs). For second order set model.first_order=false AND model.net.use_cudnn=false
# (the native GRU kernels: twice differentiable on every device, slower on a GPU).
defaults:
  - reptile_gru

algorithm: maml
first_order: true
net:
  use_cudnn: true
inner_lr: 0.05
inner_steps: 3
eval_inner_steps: null
lr: 1.0e-3
