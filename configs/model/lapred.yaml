name: lapred         # used in member paths
scale: demo          # demo: CPU demo settings; official: the official repository's (${by_scale:DEMO,OFFICIAL} below)
decoder: xy          # xy: LaPred's own K mode heads of xy; path: the lane-path ablation
epochs: {xy: 8, path: 12}  # training length per decoder on the demo world, CPU
max_epochs: ${model.epochs.${model.decoder}}
batch_size: ${by_scale:64,64}  # training batch (train.yaml passes it to data.batch_size)
module:
  _target_: models.lapred.build   # models/lapred/member.py: LaPredMember, parts chosen by decoder
  decoder: ${model.decoder}
  xy:                  # LaPred's own parts (models/lapred/decoder_xy.py)
    num_modes: 10
    hidden: 32           # half the width runs twice the epochs in the same time, and does better
    lr: 3.0e-3
    weight_decay: 0.0
    encoder:             # models/lapred/encoder.py
      lane_stride: 4       # conv stride over the 50 candidate points before the LSTM
    head: {}             # models/lapred/decoder_xy.py: K = num_modes heads, no settings of its own
    loss:                # models/lapred/losses.py: LaPredLoss
      w_regression: 1.0    # winner-takes-all smooth L1 (the mode with the closest endpoint)
      w_mode: 1.0          # mode classification (CE on the least squared error mode)
      w_lane: 0.3          # lane classification (lane attention on cand_label)
      w_offlane: 1.0       # off-lane: further from the labelled lane than the ground truth
  path:                # the lane-path ablation (models/lapred/decoder_path.py)
    num_modes: 10
    hidden: 32
    lr: 3.0e-3
    weight_decay: 0.0
    encoder:
      lane_stride: 2
    head:
      heads_per_lane: 6    # J speed/offset profiles decoded along every candidate lane
      nms_distance: 0.5    # m: output modes closer than this (max pointwise) are merged
      shortlist: 30        # the most probable (lane, head) pairs that the suppression chooses among
    loss:                # LaPredPathLoss
      w_regression: 1.0
      w_mode: 0.5
      w_lane: 0.5
      w_offlane: 0.1
      offlane_margin: 1.0  # metres from the lane before the hinge bites
      lane_tolerance: 1.0  # m: every candidate the ground truth stays this close to is a right lane
