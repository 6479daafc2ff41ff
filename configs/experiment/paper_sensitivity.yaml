# How much of the default solver's lead over Algorithm 1 survives tuning Algorithm 1:
# every (steps, lr, init) of the grid on the ensemble, at every k, with q-risk and time,
# next to the default solver (reference).
name: paper_sensitivity
default_name: paper_sensitivity
solver: mbrm_paper          # configs/sampler/mbrm_paper.yaml: Algorithm 1
reference: mbrm             # configs/sampler/mbrm.yaml: the default (k-median) solver
steps: [256, 1024]
lr: [0.1, 0.5]
init: [proposals, gaussian]
