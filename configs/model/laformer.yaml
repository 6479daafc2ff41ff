name: laformer       # used in member paths
scale: demo          # demo: CPU demo settings; official: the official repository's (${by_scale:DEMO,OFFICIAL} below)
decoder: xy          # xy: LAformer's Laplace GRU decoder + refinement; path: the lane-path ablation
# Official values: mengmengliu1998/LAformer, README.md (nuScenes, 10 modes: --hidden_size 64
# --train_batch_size 32 --topk 4 --num_train_epochs 100 --lane_loss_weight 0.9),
# src/train.py (Adam lr 1e-3, learning_rate_decay_nuscenes_10: x0.5 every 10 epochs),
# src/modeling/vectornet.py (agent-lane decoder layers: 8 heads, 1 layer on nuScenes) and
# src/modeling/laplace_decoder.py (dense scoring and top-k aggregation layers: 32 heads).
epochs: {xy: "${by_scale:32,100}", path: 8}  # training length per decoder (demo: see docs/members.md)
max_epochs: ${model.epochs.${model.decoder}}
batch_size: ${by_scale:64,32}  # training batch (train.yaml passes it to data.batch_size)
module:
  _target_: models.laformer.build   # models/laformer/member.py: LAformerMember, parts chosen by decoder
  decoder: ${model.decoder}
  xy:                  # LAformer's own parts (models/laformer/decoder_xy.py)
    num_modes: 10      # F modes
    hidden: ${by_scale:32,64}
    lr: ${by_scale:3.0e-3,1.0e-3}
    weight_decay: 0.0  # LAformer: torch.optim.Adam without weight decay
    schedule:          # demo: cosine to 0.05 lr; LAformer: x0.5 every 10 epochs
      kind: ${by_scale:cosine,step}
      eta_min_ratio: 0.05
      step_epochs: 10
      gamma: 0.5
    encoder:           # models/laformer/encoder.py
      vector_behind: 5.0 # metres; lane vectors further behind the target are not encoded
      vector_side: 35.0  # metres; nor those further to either side
      heads: ${by_scale:2,8}     # attention heads of the agent-lane decoder layers
      layers: 1                  # decoder layers each way (LAformer on nuScenes: 1)
      # Lane self-attention (every lane vector attends to all of its sample's, ~135 here)
      # costs more than the rest of the member on a CPU: left out at the demo scale.
      lane_self_attention: ${by_scale:false,true}
    aggregator:        # models/laformer/aggregator.py: dense lane scoring
      topk: 4            # lane vectors per future step aggregated into the context (LAformer: 4 for 10 modes)
      heads: ${by_scale:2,32}    # attention heads of the scoring and aggregation layers
      lane_self_attention: ${by_scale:false,true}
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
