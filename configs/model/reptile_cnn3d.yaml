# Reptile on the paper's reacher 3D CNN (lfo.meta.reptile_adapt; learn2learn has no Reptile class).
# Training: an independent copy takes `inner_steps` full-batch SGD steps on the whole episode
# (demo and target snippets); the outer Adam step follows theta - mean(theta_adapted) over the
# meta-batch. Evaluation: `eval_inner_steps` steps on the demo only.
defaults:
  - maml_cnn3d

algorithm: reptile
reptile_inner_optimizer: sgd
inner_lr: 0.01
inner_steps: 5
eval_inner_steps: 10
lr: 1.0e-4
