# MBRM on a mix of the ADE risk and a smooth miss-rate risk (sigmoid((max_t d - 2 m) / tau));
# k-median init, then an Adam polish on the true mixed risk.
_target_: sampling.get_sampler
name: mbrm
mode: default
risk:
  ade: 1.0
  miss: 0.5
tau: 0.25
polish_steps: 64
seed: 0
