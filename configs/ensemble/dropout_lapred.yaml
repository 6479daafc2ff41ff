# One MC-dropout member; each of its P passes pools as a pseudo-member.
name: dropout_lapred
members:
  - {model: lapred, variant: dropout, seeds: [0]}
