name: 3x_lapred
members:
  - {model: lapred, variant: deterministic, seeds: [0, 1, 2]}
