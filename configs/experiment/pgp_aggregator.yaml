# MBRM inside PGP: the ensemble's PGP members re-predict the split with each aggregator
# (kmeans: PGP's own clustering of its 1000 samples; mbrm: the default MBRM solver on the
# same samples, uniform weights), scored alone with Top-k, then pooled into the ensemble
# with MBRM. Rows carry `aggregator` (and `seed`, `ms_per_batch` for single members).
name: pgp_aggregator
default_name: pgp_aggregator
family: pgp
aggregators: [kmeans, mbrm]
ks: [5, 10]
member_method: topk    # a single member's k most probable modes
ensemble_method: mbrm  # the pooled ensemble's selection
