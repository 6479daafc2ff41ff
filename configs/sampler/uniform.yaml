# Uniform: k valid proposals uniformly at random, without replacement.
# Built by hydra.utils.instantiate(cfg): sampling.get_sampler(name, **options) returns the
# sampler (traj [A,S,T,2], weight [A,S], k) -> Selection. Options not set here take the
# code defaults; sampling/README.md lists every option, its default and the files that
# change it (a generated table, checked by tests/test_sampling.py).
_target_: sampling.get_sampler
name: uniform
seed: 0
