name: lapred         # used in member paths
max_epochs: 10       # training length for the demo world on CPU
module:
  _target_: models.lapred.LaPredMember
  num_modes: 10
  hidden: 32
  lr: 1.0e-3
  weight_decay: 0.0
  lane_stride: 2       # conv stride over the 50 candidate points before the LSTM
  w_regression: 1.0    # winner-takes-all smooth L1
  w_mode: 0.5          # mode classification (CE on the best mode)
  w_lane: 0.5          # lane classification on cand_label
  w_offlane: 0.1       # off-lane hinge on the best mode
  offlane_margin: 2.0  # metres from the labelled candidate before the hinge bites
  cv_anchor: true      # regress offsets from the constant-velocity extrapolation
