# MBRM returning one ordered list whose first 1, first 5 and all 10 are optimised together
# (weights per prefix size). Use with k=10; take the first k for k=1, 5.
# Built by hydra.utils.instantiate(cfg): sampling.get_sampler(name, **options) returns the
# sampler (traj [A,S,T,2], weight [A,S], k) -> Selection. Options not set here take the
# code defaults; sampling/README.md lists every option, its default and the files that
# change it (a generated table, checked by tests/test_sampling.py).
_target_: sampling.get_sampler
name: mbrm
ordered:
  1: 1.0
  5: 1.0
  10: 1.0
seed: 0
