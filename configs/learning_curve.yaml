# python -m experiments.learning_curve model=<lapred|pgp|laformer> epochs=[4,8,16,32,64] [seed=0]
# One member per epoch count, trained by train.py (every other override goes to it too, e.g.
# data.synthetic.seed=1 or model.module.xy.lr=1e-3), scored on `split` with the official
# metrics. Schema (types, ranges): experiments/learning_curve.py CurveConfig.
defaults:
  - learning_curve_schema
  - model: lapred
  - data: synthetic
  - _self_

epochs: [4, 8, 16, 32, 64]   # training lengths, one member each (model.epochs.<decoder>=N)
seed: 0                      # the members' seed
split: val                   # scored split (its proposals are the only ones written)
train: [trainer=demo, data.num_workers=0]  # how every member trains: as demo.py trains
name: null                   # result folder under results/; null: learning_curve-<model>
force: false                 # retrain the members (a member trained with another config is
                             # refused, not reused: train.py names the settings that differ)

paths:
  root: artifacts            # members under curves/, results under results/

hydra:
  run:
    dir: ${paths.root}/hydra/learning_curve/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
