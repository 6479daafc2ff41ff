# NMS+KMeans: NMS by ADE threshold (metres; tune on train_val) initialises k-means.
_target_: sampling.get_sampler
name: nms_kmeans
threshold: 2.0
weighted: true
max_iter: 100
