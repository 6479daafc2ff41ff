# Table I's ensemble: 4 seeds x {LaPred, LAformer, PGP} = 12 members, 120 proposals.
name: 4x_mixed
members:
  - {model: lapred, variant: deterministic, seeds: [0, 1, 2, 3]}
  - {model: laformer, variant: deterministic, seeds: [0, 1, 2, 3]}
  - {model: pgp, variant: deterministic, seeds: [0, 1, 2, 3]}
