# Top-k: the k highest-weight proposals.
_target_: sampling.get_sampler
name: topk
