# Table I: every sampler on one ensemble, each member family's Top-k, the oracle.
name: table1
default_name: table1-${ensemble.name}
