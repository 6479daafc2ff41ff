# python -m data.preprocess [data=synthetic|nuscenes] [data.dataroot=...] [splits=[val]]
defaults:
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
