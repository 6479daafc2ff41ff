# A synthetic nuScenes world, generated on first use (data.synthetic.generate_world).
_target_: data.datamodule.NuScenesDataModule
_convert_: all              # plain dicts and lists for the datamodule
synthetic:
  preset: demo       # tiny | demo | full
  seed: 0
dataroot: ${paths.root}/worlds/${data.synthetic.preset}-seed${data.synthetic.seed}
version: v1.0-trainval
cache_root: ${paths.root}/cache
batch_size: 64             # global; per device = batch_size // world_size under DDP
num_workers: 2             # DataLoader workers
preprocess_workers: 2      # processes building the cache
flip_prob: 0.5             # random horizontal flips, training only
skip_errors: false         # true: skip samples that cannot be built (listed in the manifest)
shard_size: 256            # samples per cache shard
pin_memory: false
progress: true
# Every setting that changes a sample (all enter the cache key). Types and ranges:
# data/config.py (DataConfig) and data/features.py (SampleSettings).
sample:
  extent: [-50.0, 50.0, -20.0, 80.0]   # agent frame xmin xmax ymin ymax, m
  lane_resolution: 1.0
  proximal_radius: 4.0
  proximal_yaw: 0.7853981633974483
  start_radius: 4.0
  start_yaw: 0.7853981633974483
  visit_radius: 4.0
  agent_lane_radius: 3.0
  cand_forward: 80.0
  cand_backward: 20.0
  cand_agent_radius: 2.0
  cand_dedup: 1.0
