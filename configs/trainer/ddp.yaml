# Several processes (one per device), gradients averaged by DDP. Each process takes
# data.meta_batch_size episodes of the step's stream, so a step sees meta_batch_size x devices
# x num_nodes episodes (docs/scaling.md). On CPU: trainer=ddp trainer.accelerator=cpu trainer.devices=2
# (gloo backend). Several machines: +trainer.num_nodes=N.
defaults:
  - default
strategy: ddp
accelerator: auto
devices: 2
# BatchNorm normalises each video by its own statistics: nothing to synchronise
sync_batchnorm: false
