# @package _global_
# Time-ordering reward networks g, one per subtask (REFERENCE §4, paper eq. 3-4):
# `python train.py model=reward_pairwise data=reward_clips "callbacks=[default,ppo_evaluation]"`.
# R_t = g(o_0, o_{t+1}) - g(o_0, o_t); metrics val/pair_acc, val/spearman_own, val/spearman_other.
# the reward model logs no val/miou: keep its best checkpoint by pair accuracy
checkpoint_monitor: val/pair_acc

model:
  _target_: lfo.models.reward_module.RewardPairwiseModule
  n_subtasks: ${data.n_subtasks}
  lr: 1.0e-3
  weight_decay: 0.0
  image_size: 64
  embed_dim: 32
  hidden_dim: 32
  # how g joins the two frames: concat (the paper) | difference (g(o, o') = h(o') - h(o), a
  # per-frame progress score; the reward is then a potential of the current frame alone)
  order_head: concat
  # how g sees one frame: paper (REFERENCE §4's CNN, down to a 2x2 grid) | keypoints (beyond the
  # paper: a spatial softmax gives the expected image positions of 16 learned features)
  embedder: paper
  # g's per subtask (beyond the paper: > 1 is an ensemble of independently initialised g's, each
  # trained on its own loss; the reward is their mean)
  ensemble: 1
  # progress (the paper: R_t = g(o_0, o_{t+1}) - g(o_0, o_t)) | potential (beyond the paper, needs
  # order_head=difference: R_t = h(o_{t+1}) - h(demo's goal frame), a state reward)
  reward_form: progress
  # multiplies every learned reward (the paper: 1)
  reward_scale: 1.0
  # fine-tune from a reward checkpoint (weights only); resuming is ckpt_path=
  init_from: null
  # write plots/reward_cumulative.png (the paper's Fig. 3) at the end of training
  figure: true
