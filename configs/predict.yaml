# python predict.py ensemble=4x_mixed sampler=mbrm_ordered k=10 split=val out=sub.json
# Runs the members' checkpoints in memory (no proposal files) and writes the devkit's
# submission JSON. Schema (types, ranges): predict.py PredictConfig.
defaults:
  - predict_schema
  - data: synthetic
  - ensemble: 4x_mixed
  - sampler: mbrm_ordered
  - trainer: cpu
  - _self_

out: ???             # the submission JSON to write (temp name, then renamed)
k: 10                # trajectories per agent
split: val           # the prediction-challenge split to forecast
tokens: null         # or a list of "<instance>_<sample>" tokens of data.dataroot (any split)
seed: 0              # torch seed before every sampler call (as evaluate.py)
threads: 1           # torch CPU threads per process
batch_size: null     # null = data.batch_size: the batches train.py cut the proposal files into
member_weights: null # one weight per member (summing to 1), or null for uniform
force: false         # replace an existing out file

paths:
  root: artifacts

hydra:
  run:
    dir: ${paths.root}/hydra/predict/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
