# The demo's trainer (demo.py, experiments.learning_curve): cpu.yaml, validating once, after
# the last epoch, on a quarter of train_val's batches.
#
# Validation while fitting only picks best.ckpt. Validated once, best.ckpt is the last
# epoch's weights: no epoch is chosen on any split (train_val is only validated on, val only
# scored), and every schedule ends the fit at its lowest learning rate (cosine at its floor,
# step after its last drop). member.yaml's last_val_metrics are that quarter's: a check that
# the member learnt, not a result. trainer=cpu validates every epoch instead, at a pass per
# epoch, and may keep an earlier epoch's weights.
defaults:
  - cpu
  - _self_

check_val_every_n_epoch: ${model.max_epochs}
limit_val_batches: 0.25
num_sanity_val_steps: 0
