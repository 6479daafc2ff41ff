# KMeans: k-means++ seeded (seed), q-weighted k-means in trajectory space, then the
# proposal nearest each centre.
_target_: sampling.get_sampler
name: kmeans
seed: 0
weighted: true
max_iter: 100
