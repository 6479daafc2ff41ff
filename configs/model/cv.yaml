name: cv             # used in member paths
decoder: cv          # no learned decoder: the constant-velocity rollout
batch_size: 64
max_epochs: 1        # nothing is fitted; one pass lets Lightning validate and checkpoint
module:
  _target_: models.constant_velocity.ConstantVelocity
  num_modes: 1
  speed_from: feature  # the devkit's velocity magnitude; "history" = last two valid steps
