name: pgp            # used in member paths
max_epochs: 8        # training length for the demo world on CPU
module:
  _target_: models.pgp.PGPMember
  num_modes: 10
  hidden: 32
  lr: 1.0e-3
  weight_decay: 0.0
  gat_layers: 2          # graph attention layers over successor + proximal edges
  latent_dim: 5          # z ~ N(0, I) of the decoder
  max_traversal: 8       # nodes per sampled traversal
  traversals_train: 48   # sampled traversals (= decoded samples) per target in training
  traversals_eval: 200   # ... at validation / prediction
  kmeans_iters: 8        # batched k-means iterations clustering the samples into modes
  w_policy: 1.0          # weight of the traversal policy NLL
  eval_seed: 0           # fixed sampling seed at eval, so deterministic members repeat exactly
  lane_stride: 2         # GRU over every 2nd lane pose
  w_teacher: 1.0         # decoder along the ground-truth traversal (best of teacher_draws z)
  teacher_draws: 4
  cv_anchor: true      # regress offsets from the constant-velocity extrapolation
