name: pgp            # used in member paths
scale: demo          # demo: CPU demo settings; official: the official repository's (${by_scale:DEMO,OFFICIAL} below)
decoder: xy          # xy: PGP's latent-variable xy decoder + k-means; path: the lane-path ablation
aggregator: kmeans   # samples -> modes at inference: kmeans (PGP's own) or mbrm (xy decoder)
epochs:              # training length per decoder (demo: on the demo world, CPU)
  xy: ${by_scale:32,100}
  path: 12
max_epochs: ${model.epochs.${model.decoder}}
batch_size: ${by_scale:64,32}  # training batch (train.yaml passes it to data.batch_size; PGP: 32)
module:
  _target_: models.pgp.build   # models/pgp/member.py: PGPMember, parts chosen by decoder
  decoder: ${model.decoder}
  xy:                    # PGP's own parts (models/pgp/decoder_xy.py)
    # Official values: nachiket92/PGP configs/pgp_gatx2_lvm_traversal.yml (widths, heads,
    # horizon, samples, clusters, batch 32, lr 1e-3, StepLR 10 / 0.5), train_eval/trainer.py
    # (AdamW, the scheduler stepped per epoch) and its README (train.py -n 100: 100 epochs).
    num_modes: 10        # K: k-means clusters = modes (PGP: num_clusters 10)
    hidden: 32           # PGP: every encoding 32 wide
    lr: ${by_scale:6.0e-3,1.0e-3}
    weight_decay: ${by_scale:0.0,0.01}  # PGP: torch's AdamW default, 0.01
    schedule:            # demo: cosine to 0.05 lr over the short fit; PGP: StepLR(10, 0.5)
      kind: ${by_scale:cosine,step}
      step_epochs: 10
      gamma: 0.5
    aggregator: ${model.aggregator}
    encoder:             # models/pgp/encoder.py
      gat_layers: 2        # PGP: num_gat_layers 2
      lane_stride: ${by_scale:4,1}  # the node GRU reads every lane_stride-th pose (PGP: all)
      graph_attention: pgp # PGP's GAT: dot-product attention over all edges both ways
      embedding: 16        # the GRUs' input embedding (PGP: *_emb_size 16)
    traversal:           # models/pgp/aggregator.py: the policy's sampled traversals
      max_traversal: 15    # nodes per sampled traversal (PGP: horizon 15)
      # One sample count in training, validation and eval: the loss trains the estimator
      # (k-means means of that many samples) that the proposals use. PGP: 1000 everywhere.
      samples_train: ${by_scale:64,1000}
      samples_val: ${model.module.xy.traversal.samples_train}
      samples_eval: ${model.module.xy.traversal.samples_train}
      eval_seed: 0         # fixed sampling seed at eval, so deterministic members repeat exactly
      attention_heads: ${by_scale:1,32}    # PGP: num_heads 32
      attention_width: ${by_scale:32,128}  # PGP: emb_size 128
    head:                # models/pgp/decoder_xy.py: the LVM decoder
      latent_dim: 5        # z ~ N(0, I), as in PGP (lv_dim 5)
      decoder_hidden: 128  # PGP: hidden_size 128
    modes:               # models/pgp/modes.py: k-means of the samples
      kmeans_iters: 20     # PGP: scikit-learn KMeans, max_iter 20, init random
      kmeans_stride: 3     # k-means on steps 0, 3, 6, 9, as PGP (0::3)
      probabilities: rank  # rank: PGP's Ward-merge ranking, 1/rank; size: cluster sizes
    loss:                # models/pgp/losses.py: PGPLoss
      w_modes: 1.0         # minADE_K of the cluster means (PGP: 1)
      w_policy: 0.5        # behaviour cloning of the ground-truth traversal (PGP: 0.5)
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
