# Lightning DDP across all visible GPUs (set devices / num_nodes for clusters).
# On CPU (tests): trainer=ddp trainer.accelerator=cpu trainer.devices=2 (gloo backend).
accelerator: gpu
devices: -1
num_nodes: 1
strategy: ddp
precision: 32-true
deterministic: false
gradient_clip_val: 1.0
log_every_n_steps: 10
enable_progress_bar: true
