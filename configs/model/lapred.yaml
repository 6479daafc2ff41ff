name: lapred         # used in member paths
scale: demo          # demo: CPU demo settings; official: the official repository's (${by_scale:DEMO,OFFICIAL} below)
# Official values: bdokim/LaPred, Lapred_original.py's config (num_epochs 31, lr [1e-3, 1e-4]
# at lr_epochs [30], batch_size 512, n_*_p/_b 128, num_mods 10, Adam without weight decay)
# and its Lane_Process (Conv1d k = 3, stride 1 over the 50 lane points).
decoder: xy          # xy: LaPred's own K mode heads of xy; path: the lane-path ablation
epochs:              # training length per decoder (demo: on the demo world, CPU)
  # Demo: the learning curve (seed 0, val minADE_5 / MR_5) was 2.39 / 0.84 at 8 epochs,
  # 2.01 / 0.77 at 16, 2.01 / 0.75 at 24, 1.66 / 0.70 at 32, 1.65 / 0.67 at 40.
  xy: ${by_scale:32,31}
  path: 12
max_epochs: ${model.epochs.${model.decoder}}
batch_size: ${by_scale:64,512}  # training batch (train.yaml passes it to data.batch_size)
module:
  _target_: models.lapred.build   # models/lapred/member.py: LaPredMember, parts chosen by decoder
  decoder: ${model.decoder}
  xy:                  # LaPred's own parts (models/lapred/decoder_xy.py)
    num_modes: 10
    hidden: ${by_scale:32,128}  # demo: half the width runs twice the epochs in the same time
    lr: ${by_scale:3.0e-3,1.0e-3}
    weight_decay: 0.0
    schedule:            # models/member.py ScheduleSettings
      kind: ${by_scale:cosine,step}
      eta_min_ratio: 0.05  # cosine: down to 0.05 lr at the last step
      step_epochs: 30      # step: LaPred's 1e-3 -> 1e-4 at epoch 30 (of 31)
      gamma: 0.1
    encoder:             # models/lapred/encoder.py
      lane_stride: ${by_scale:4,1}  # conv stride over the 50 candidate points before the LSTM
      lane_kernel: ${by_scale:5,3}  # conv width: its windows reach every one of the 50 points
    head: {}             # models/lapred/decoder_xy.py: K = num_modes heads, no settings of its own
    loss:                # models/lapred/losses.py: LaPredLoss
      w_regression: 1.0    # winner-takes-all smooth L1 (the mode with the closest endpoint)
      w_mode: 1.0          # mode classification (CE on the least squared error mode)
      w_lane: 0.3          # lane classification (lane attention on cand_label)
      w_offlane: 1.0       # off-lane: further from the labelled lane than the ground truth
      lane_radius: 5.0     # m: no candidate this close to the target is LaPred's "no lane"
  path:                # the lane-path ablation (models/lapred/decoder_path.py)
    num_modes: 10
    hidden: 32
    lr: 3.0e-3
    weight_decay: 0.0
    encoder:
      lane_stride: 2
      lane_kernel: 3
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
