# One MC-dropout member; each of its P passes pools as a pseudo-member.
name: dropout_pgp
members:
  - {model: pgp, variant: dropout, seeds: [0]}
