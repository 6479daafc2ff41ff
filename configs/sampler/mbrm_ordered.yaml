# MBRM returning one ordered list whose first 1, first 5 and all 10 are optimised
# together (weights per prefix size). Use with k=10; take the first k for k=1, 5.
_target_: sampling.get_sampler
name: mbrm
mode: default
risk: ade
ordered:
  1: 1.0
  5: 1.0
  10: 1.0
seed: 0
