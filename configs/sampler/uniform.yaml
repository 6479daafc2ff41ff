# Uniform: k proposals drawn uniformly among the valid ones, without replacement.
# Every file here is built with hydra.utils.instantiate(cfg): it calls
# sampling.get_sampler(name, **options) and returns the sampler callable
# (traj [A,S,T,2], weight [A,S], k) -> Selection.
_target_: sampling.get_sampler
name: uniform
seed: 0
