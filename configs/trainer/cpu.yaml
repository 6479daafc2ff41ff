# Lightning Trainer arguments (max_epochs comes from the model config).
accelerator: cpu
devices: 1
num_nodes: 1
strategy: auto
precision: 32-true
deterministic: true
gradient_clip_val: 1.0
log_every_n_steps: 10
enable_progress_bar: true
