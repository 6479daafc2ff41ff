# Categorical: k proposals drawn from the weights w / M (without replacement by default).
_target_: sampling.get_sampler
name: categorical
seed: 0
with_replacement: false
