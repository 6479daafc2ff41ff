# A deep-ensemble member: no dropout, one prediction pass.
name: deterministic
dropout: 0.0
passes: 1
