# python train.py model=<lapred|pgp|laformer|cv> seed=<int> [variant=dropout] [trainer=gpu|ddp]
# Schema (types, ranges): train.py TrainConfig; data/config.py DataConfig.
defaults:
  - train_schema
  - data: synthetic
  - model: lapred
  - variant: deterministic
  - trainer: cpu
  - _self_

seed: ???            # required: one seed = one ensemble member
force: false         # retrain a member that is already complete
threads: 1           # torch CPU threads (null = torch's default). On a shared 2-core machine
                     # more threads thrash: 345 vs 12 samples/s measured with 1 vs 2.
predict_splits: [val, train_val]
monitor: val/minADE_5
extra_callbacks: []  # Lightning callbacks as {_target_: ...} dicts

paths:
  root: artifacts
data:
  batch_size: ${model.batch_size}  # the model's (its scale's); data.batch_size=N still wins
member_dir: ${paths.root}/members/${model.name}/${variant.name}/seed=${seed}

hydra:
  run:
    dir: ${paths.root}/hydra/train/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: ${paths.root}/hydra/train-multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
