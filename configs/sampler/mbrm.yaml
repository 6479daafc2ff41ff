# MBRM, our default solver: greedy facility-location init, Lloyd/Weiszfeld k-median
# refinement to convergence (tol), best of `restarts` initialisations.
_target_: sampling.get_sampler
name: mbrm
mode: default
risk: ade
restarts: 1
tol: 1.0e-3
max_iter: 100
seed: 0
