# MBRM on a mix of the ADE risk and a smooth miss rate (sigmoid((max_t d - 2 m) / tau)):
# the k-median start, then an Adam polish on the true mixed risk (64 steps by default).
# Built by hydra.utils.instantiate(cfg): sampling.get_sampler(name, **options) returns the
# sampler (traj [A,S,T,2], weight [A,S], k) -> Selection. Options not set here take the
# code defaults; sampling/README.md lists every option, its default and the files that
# change it (a generated table, checked by tests/test_sampling.py).
_target_: sampling.get_sampler
name: mbrm
risk:
  ade: 1.0
  miss: 0.5
seed: 0
