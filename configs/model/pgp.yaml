name: pgp            # used in member paths
decoder: xy          # xy: PGP's latent-variable xy decoder + k-means; path: the lane-path ablation
aggregator: kmeans   # samples -> modes at inference: kmeans (PGP's own) or mbrm (xy decoder)
epochs: {xy: 4, path: 12}  # training length per decoder on the demo world, CPU
max_epochs: ${model.epochs.${model.decoder}}
module:
  _target_: models.pgp.build
  decoder: ${model.decoder}
  xy:                    # models.pgp.PGPMember
    num_modes: 10        # K: k-means clusters = modes
    hidden: 32
    lr: 6.0e-3
    weight_decay: 0.0
    gat_layers: 2        # graph attention layers over successor + proximal edges
    lane_stride: 4       # GRU over every 4th lane pose
    latent_dim: 5        # z ~ N(0, I), as in PGP
    decoder_hidden: 128
    max_traversal: 8     # nodes per sampled traversal (PGP: 15 on nuScenes)
    samples_train: 32    # traversal + z samples per target while training
    samples_val: 200     # ... in validation while fitting (only picks the best checkpoint)
    samples_eval: 1000   # ... for proposals and test (PGP: 1000)
    kmeans_iters: 10
    kmeans_stride: 3     # k-means on every 3rd step, as PGP
    probabilities: rank  # rank: PGP's Ward-merge ranking, 1/rank; size: cluster sizes
    aggregator: ${model.aggregator}
    w_modes: 1.0         # minADE_K of the cluster means
    w_policy: 0.5        # behaviour cloning of the ground-truth traversal
    eval_seed: 0         # fixed sampling seed at eval, so deterministic members repeat exactly
  path:                  # models.pgp_path.PGPPathMember (ablation)
    num_modes: 10
    hidden: 32
    lr: 3.0e-3
    weight_decay: 0.0
    gat_layers: 2
    latent_dim: 32
    latent: categorical
    latent_modes: 6
    max_traversal: 8
    traversals_train: 24
    traversals_val: 64
    traversals_eval: 200
    kmeans_iters: 8
    clusters: 30
    selection: coverage
    coverage_radius: 1.5
    representative: medoid
    w_modes: 1.0
    w_policy: 1.0
    w_teacher: 1.0
    teacher_draws: 6
    w_prior: 0.5
    eval_seed: 0
    lane_stride: 2
    path_stride: 2
    leader_points: 48
    max_lateral: 2.0
    reach_cue: false
