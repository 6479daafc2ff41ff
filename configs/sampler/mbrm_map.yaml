# MBRM with the map-aware risk: expected minADE plus lambda x the mean off-road penalty of
# the selected trajectories (sampling/offroad.py; the drivable-area field is passed per
# call, see evaluate.py experiment=map_risk). The default solver runs the k-median, then
# polishes on the mixed risk (Adam, best iterate kept); a map term needs longer, larger
# steps than the ADE polish to bring a trajectory back across a road edge.
_target_: sampling.get_sampler
name: mbrm
risk: {ade: 1.0, offroad: 1.0}
polish_steps: 256
polish_lr: 0.1
seed: 0
