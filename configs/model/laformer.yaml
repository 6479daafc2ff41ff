name: laformer       # used in member paths
max_epochs: 8        # training length for the demo world on CPU
module:
  _target_: models.laformer.LAformerMember
  num_modes: 10
  hidden: 32
  lr: 3.0e-3
  weight_decay: 0.0
  modes_per_route: 8   # GRU-decoded speed/offset modes per candidate route
  refine: true         # second-stage refinement of each mode's speed profile and offsets
  temperature: 1.0     # metres; soft mode targets = softmax(-ADE / temperature)
  on_path_radius: 1.5  # metres; lane vectors this close to a route (and heading its way) lie on it
  lane_tolerance: 1.0  # metres; routes the ground truth stays this close to are right
  nms_distance: 2.0    # metres (the miss radius); closer proposals (max pointwise) are folded together
  shortlist: 30        # most probable (route, mode) pairs the diverse selection looks at
  vector_behind: 5.0   # metres; lane vectors further behind the target are not encoded
  vector_side: 35.0    # metres; nor those further to either side
  w_laplace: 1.0
  w_mode: 0.5
  w_route: 0.5
  w_lane: 0.5
  w_refine: 1.0
