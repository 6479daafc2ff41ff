name: 3x_pgp
members:
  - {model: pgp, variant: deterministic, seeds: [0, 1, 2]}
