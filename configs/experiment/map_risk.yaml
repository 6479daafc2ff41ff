# The map-aware risk: MBRM (configs/sampler/mbrm_map.yaml) on expected minADE + lambda x the
# mean off-road penalty of the selected trajectories, for each lambda (0 = plain MBRM), at
# k = 5 and 10, scored with the devkit's OffRoadRate of the selection.
name: map_risk
default_name: map_risk
method: mbrm_map
plain: mbrm        # lambda = 0: plain MBRM, as Table I runs it
ks: [5, 10]
lambdas: [0, 0.25, 0.5, 1, 2, 5]
resolution: 0.5     # metres per cell of the drivable-area signed distance field
margin: 50.0        # metres of off-road border kept around the drivable area
sigma: 0.5          # metres: width of the softplus penalty
