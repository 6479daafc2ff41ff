# python -m data.preprocess [data=synthetic|nuscenes] [data.dataroot=...] [splits=[val]]
# Schema (types, ranges): data/preprocess.py PreprocessConfig.
defaults:
  - preprocess_schema
  - data: synthetic
  - _self_

paths:
  root: artifacts
splits: [train, train_val, val]

hydra:
  run:
    dir: ${paths.root}/hydra/preprocess/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
