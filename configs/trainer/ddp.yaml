# Several processes; the meta-batch of each step is split across ranks.
# On CPU: trainer=ddp trainer.accelerator=cpu trainer.devices=2 (gloo backend).
defaults:
  - default
strategy: ddp
accelerator: auto
devices: 2
sync_batchnorm: false
