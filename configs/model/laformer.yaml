name: laformer       # used in member paths
max_epochs: 10       # training length for the demo world on CPU
module:
  _target_: models.laformer.LAformerMember
  num_modes: 10
  hidden: 32
  lr: 1.0e-3
  weight_decay: 0.0
  top_lanes: 3         # top-scoring lane vectors per future step conditioning the decoder
  refine: true         # second-stage residual refinement
  temperature: 1.0     # metres; soft mode targets = softmax(-ADE / temperature)
  w_laplace: 1.0
  w_mode: 1.0
  w_lane: 1.0
  w_refine: 1.0
  cv_anchor: true      # regress offsets from the constant-velocity extrapolation
  lane_sigma: 2.0      # metres; mode scores add how well a mode follows each step's scored lanes
