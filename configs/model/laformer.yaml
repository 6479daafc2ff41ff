name: laformer       # used in member paths
decoder: xy          # xy: LAformer's Laplace GRU decoder + refinement; path: the lane-path ablation
epochs: {xy: 4, path: 8}  # training length per decoder on the demo world, CPU
max_epochs: ${model.epochs.${model.decoder}}
module:
  _target_: models.laformer.build
  decoder: ${model.decoder}
  xy:                  # models.laformer.LAformerMember
    num_modes: 10      # F modes
    hidden: 32
    lr: 3.0e-3
    weight_decay: 0.0
    topk: 4            # lane vectors per future step aggregated into the context (LAformer: 4 for 10 modes)
    z_size: 2          # Gaussian z per mode, as in LAformer
    refine: true       # the second stage (motion refinement)
    vector_behind: 5.0 # metres; lane vectors further behind the target are not encoded
    vector_side: 35.0  # metres; nor those further to either side
    w_laplace: 1.0
    w_refine: 5.0      # LAformer's weight of the refinement's offset regression
    w_mode: 1.0        # soft-target cross-entropy over the modes
    w_lane: 0.9        # dense lane NLL (LAformer on nuScenes: 0.9)
    eval_seed: 0
  path:                # models.laformer_path.LAformerPathMember (ablation)
    num_modes: 10
    hidden: 32
    lr: 3.0e-3
    weight_decay: 0.0
    modes_per_route: 8
    refine: true
    temperature: 1.0
    on_path_radius: 1.5
    lane_tolerance: 1.0
    nms_distance: 2.0
    shortlist: 30
    vector_behind: 5.0
    vector_side: 35.0
    w_laplace: 1.0
    w_mode: 0.5
    w_route: 0.5
    w_lane: 0.5
    w_refine: 1.0
