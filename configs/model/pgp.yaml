name: pgp            # used in member paths
max_epochs: 12       # training length for the demo world on CPU
module:
  _target_: models.pgp.PGPMember
  num_modes: 10
  hidden: 32
  lr: 3.0e-3
  weight_decay: 0.0
  gat_layers: 2          # graph attention layers over successor + proximal edges
  latent_dim: 32         # size of z (a Gaussian draw or a learned code): wide enough to steer the
                         # decoder against its ~100 other inputs (5: MR_5 0.627, 32: 0.570)
  latent: categorical    # z: one of latent_modes learned codes drawn from a learned prior
                         # given the traversal (sharp, ranked speed modes); or gaussian N(0, I)
  latent_modes: 6
  max_traversal: 8       # nodes per sampled traversal
  traversals_train: 24   # sampled traversals (= decoded samples) per target in training
  traversals_val: 64    # ... in validation while fitting (only picks the best checkpoint)
  traversals_eval: 200   # ... for proposals and test
  kmeans_iters: 8        # batched k-means iterations clustering the samples
  clusters: 30           # k-means clusters; the num_modes proposals are chosen among them
  selection: coverage    # coverage: greedy, each next cluster covering the most samples
                         # within coverage_radius; size: the num_modes largest clusters
  coverage_radius: 1.5   # m, max pointwise
  representative: medoid # trajectory per cluster: medoid (a decoded sample) or mean
  w_modes: 1.0           # minADE_k (smooth L1, m) of the best proposal
  w_policy: 1.0          # weight of the traversal policy NLL
  w_teacher: 1.0         # decoder along the ground-truth traversal's path (best code / z draw)
  teacher_draws: 6       # z draws along the GT traversal (gaussian latent)
  w_prior: 0.5           # CE of the prior on the code that wins along the GT traversal
  eval_seed: 0           # fixed sampling seed at eval, so deterministic members repeat exactly
  lane_stride: 2         # GRU over every 2nd lane pose
  path_stride: 2         # traversal paths from every 2nd lane pose (2 m spacing)
  leader_points: 48      # the leader is looked for on the first 48 path points (~96 m)
  max_lateral: 2.0       # m: the decoder's offsets from its traversal's path are bounded by this
  reach_cue: false       # how far a traversal's lanes reach: leaks the GT distance when teacher-forced
