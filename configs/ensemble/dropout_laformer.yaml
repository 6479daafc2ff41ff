# One MC-dropout member; each of its P passes pools as a pseudo-member.
name: dropout_laformer
members:
  - {model: laformer, variant: dropout, seeds: [0]}
