_target_: lightning.Trainer
default_root_dir: ${paths.output_dir}
accelerator: auto
devices: 1
max_epochs: -1
max_steps: 1000
# validation/test adapt weights (MAML/Reptile): autograd must stay on
inference_mode: false
# validate every N optimizer steps, across epoch boundaries (episode epochs are arbitrary)
val_check_interval: 200
check_val_every_n_epoch: null
log_every_n_steps: 10
deterministic: false
enable_model_summary: false
# null: all batches
limit_train_batches: null
limit_val_batches: null
limit_test_batches: null
num_sanity_val_steps: 0
