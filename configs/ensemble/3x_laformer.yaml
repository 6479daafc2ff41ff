name: 3x_laformer
members:
  - {model: laformer, variant: deterministic, seeds: [0, 1, 2]}
