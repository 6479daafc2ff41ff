name: lapred         # used in member paths
max_epochs: 12       # training length for the demo world on CPU
module:
  _target_: models.lapred.LaPredMember
  num_modes: 10
  hidden: 32
  lr: 3.0e-3
  weight_decay: 0.0
  lane_stride: 2       # conv stride over the 50 candidate points before the LSTM
  heads_per_lane: 6    # J speed/offset profiles decoded along every candidate lane
  w_regression: 1.0    # winner-takes-all smooth L1 (among the labelled lane's heads)
  w_mode: 0.5          # head classification (CE on the winning head, given the lane)
  w_lane: 0.5          # lane classification on cand_label
  w_offlane: 0.1       # off-lane hinge on the winning head's lateral offset
  offlane_margin: 1.0  # metres from the lane before the hinge bites
  lane_tolerance: 1.0  # m: every candidate the ground truth stays this close to is a right lane
  nms_distance: 0.5    # m: output modes closer than this (max pointwise) are merged
  shortlist: 30        # the most probable (lane, head) pairs that the suppression chooses among
