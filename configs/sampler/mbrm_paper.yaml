# MBRM as in the paper (Algorithm 1): random init, Adam lr 0.1, 256 steps, batched.
_target_: sampling.get_sampler
name: mbrm
mode: paper
risk: ade
steps: 256
lr: 0.1
init: proposals
init_noise: 0.5
# native: the ADE case as one fused C kernel (same iterates, ~10x less CPU); eager: torch.
# Without a C compiler native falls back to eager with one warning line.
kernel: native
seed: 0
