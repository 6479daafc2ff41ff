# Oracle: the default MBRM solver run on a synthetic world's oracle futures [A,F,T,2] with
# uniform weights 1/F (the Bayes-optimal selection under the true law): 3 starts and a
# tight tol, since it is the floor every other row is compared with.
# Built by hydra.utils.instantiate(cfg): sampling.get_sampler(name, **options) returns the
# sampler (traj [A,S,T,2], weight [A,S], k) -> Selection. Options not set here take the
# code defaults; sampling/README.md lists every option, its default and the files that
# change it (a generated table, checked by tests/test_sampling.py).
_target_: sampling.get_sampler
name: oracle
restarts: 3
tol: 1.0e-4
seed: 0
