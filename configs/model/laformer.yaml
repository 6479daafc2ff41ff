name: laformer       # used in member paths
scale: demo          # demo: CPU demo settings; official: the official repository's (${by_scale:DEMO,OFFICIAL} below)
decoder: xy          # xy: LAformer's Laplace GRU decoder + refinement; path: the lane-path ablation
epochs: {xy: 4, path: 8}  # training length per decoder on the demo world, CPU
max_epochs: ${model.epochs.${model.decoder}}
batch_size: ${by_scale:64,64}  # training batch (train.yaml passes it to data.batch_size)
module:
  _target_: models.laformer.build   # models/laformer/member.py: LAformerMember, parts chosen by decoder
  decoder: ${model.decoder}
  xy:                  # LAformer's own parts (models/laformer/decoder_xy.py)
    num_modes: 10      # F modes
    hidden: 32
    lr: 3.0e-3
    weight_decay: 0.0
    encoder:           # models/laformer/encoder.py
      vector_behind: 5.0 # metres; lane vectors further behind the target are not encoded
      vector_side: 35.0  # metres; nor those further to either side
    aggregator:        # models/laformer/aggregator.py: dense lane scoring
      topk: 4            # lane vectors per future step aggregated into the context (LAformer: 4 for 10 modes)
    head:              # models/laformer/decoder_xy.py
      z_size: 2          # Gaussian z per mode, as in LAformer
      refine: true       # the second stage (motion refinement)
      min_scale: 1.0e-3  # floor of the Laplace scales
      eval_seed: 0
    loss:              # models/laformer/losses.py: LAformerLoss
      w_laplace: 1.0
      w_refine: 5.0      # LAformer's weight of the refinement's offset regression
      w_mode: 1.0        # soft-target cross-entropy over the modes
      w_lane: 0.9        # dense lane NLL (LAformer on nuScenes: 0.9)
  path:                # the lane-path ablation (models/laformer/decoder_path.py)
    num_modes: 10
    hidden: 32
    lr: 3.0e-3
    weight_decay: 0.0
    encoder:
      vector_behind: 5.0
      vector_side: 35.0
    aggregator:
      on_path_radius: 1.5
    head:
      modes_per_route: 8
      refine: true
      nms_distance: 2.0
      shortlist: 30
    loss:              # LAformerPathLoss
      w_laplace: 1.0
      w_mode: 0.5
      w_route: 0.5
      w_lane: 0.5
      w_refine: 1.0
      temperature: 1.0
      lane_tolerance: 1.0
