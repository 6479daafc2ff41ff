# MC dropout ("Dropout + X", Table II): dropout in training, P stochastic passes at prediction.
name: dropout
dropout: 0.1
passes: 3
