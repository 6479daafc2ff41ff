# Oracle: the default MBRM solver, to be run on a synthetic world's oracle futures
# [A,F,T,2] with uniform weights 1/F (the Bayes-optimal selection under the true law).
_target_: sampling.get_sampler
name: oracle
risk: ade
restarts: 3
tol: 1.0e-4
seed: 0
