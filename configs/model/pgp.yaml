name: pgp            # used in member paths
scale: demo          # demo: CPU demo settings; official: the official repository's (${by_scale:DEMO,OFFICIAL} below)
decoder: xy          # xy: PGP's latent-variable xy decoder + k-means; path: the lane-path ablation
aggregator: kmeans   # samples -> modes at inference: kmeans (PGP's own) or mbrm (xy decoder)
epochs: {xy: 4, path: 12}  # training length per decoder on the demo world, CPU
max_epochs: ${model.epochs.${model.decoder}}
batch_size: ${by_scale:64,64}  # training batch (train.yaml passes it to data.batch_size)
module:
  _target_: models.pgp.build   # models/pgp/member.py: PGPMember, parts chosen by decoder
  decoder: ${model.decoder}
  xy:                    # PGP's own parts (models/pgp/decoder_xy.py)
    num_modes: 10        # K: k-means clusters = modes
    hidden: 32
    lr: 6.0e-3
    weight_decay: 0.0
    aggregator: ${model.aggregator}
    encoder:             # models/pgp/encoder.py
      gat_layers: 2        # graph attention layers over successor + proximal edges
      lane_stride: 4       # GRU over every 4th lane pose
    traversal:           # models/pgp/aggregator.py: the policy's sampled traversals
      max_traversal: 8     # nodes per sampled traversal (PGP: 15 on nuScenes)
      samples_train: 32    # traversal + z samples per target while training
      samples_val: 200     # ... in validation while fitting (only picks the best checkpoint)
      samples_eval: 1000   # ... for proposals and test (PGP: 1000)
      eval_seed: 0         # fixed sampling seed at eval, so deterministic members repeat exactly
    head:                # models/pgp/decoder_xy.py: the LVM decoder
      latent_dim: 5        # z ~ N(0, I), as in PGP
      decoder_hidden: 128
    modes:               # models/pgp/modes.py: k-means of the samples
      kmeans_iters: 10
      kmeans_stride: 3     # k-means on every 3rd step, as PGP
      probabilities: rank  # rank: PGP's Ward-merge ranking, 1/rank; size: cluster sizes
    loss:                # models/pgp/losses.py: PGPLoss
      w_modes: 1.0         # minADE_K of the cluster means
      w_policy: 0.5        # behaviour cloning of the ground-truth traversal
  path:                  # the lane-path ablation (models/pgp/decoder_path.py)
    num_modes: 10
    hidden: 32
    lr: 3.0e-3
    weight_decay: 0.0
    aggregator: ${model.aggregator}  # kmeans only: the ablation picks its proposals itself
    encoder:
      gat_layers: 2
      lane_stride: 2
    traversal:
      max_traversal: 8
      samples_train: 24
      samples_val: 64
      samples_eval: 200
      eval_seed: 0
    head:
      latent: categorical
      latent_dim: 32
      latent_modes: 6
      teacher_draws: 6
      path_stride: 2
      leader_points: 48
      max_lateral: 2.0
      reach_cue: false
    modes:               # PathModes: medoids of k-means clusters
      kmeans_iters: 8
      clusters: 30
      selection: coverage
      coverage_radius: 1.5
      representative: medoid
    loss:                # PGPPathLoss
      w_modes: 1.0
      w_policy: 1.0
      w_teacher: 1.0
      w_prior: 0.5
