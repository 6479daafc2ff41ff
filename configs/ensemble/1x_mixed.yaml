name: 1x_mixed
members:
  - {model: lapred, variant: deterministic, seeds: [0]}
  - {model: laformer, variant: deterministic, seeds: [0]}
  - {model: pgp, variant: deterministic, seeds: [0]}
