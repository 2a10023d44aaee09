# All knobs of the pipeline. Each DVC stage declares exactly the keys it reads.
# The task stream T1..T8 of the paper (Table I order); DVC makes one simulate/preprocess stage per entry.
scenarios:
  - DR_USA_Intersection_MA
  - DR_USA_Roundabout_FT
  - DR_CHN_Roundabout_LN
  - DR_CHN_Merging_ZS2
  - DR_DEU_Roundabout_OF
  - DR_USA_Intersection_EP0
  - DR_USA_Intersection_GL
  - DR_CHN_Merging_ZS0

data:
  # Root of INTERACTION v1.2-format tracks: <raw_root>/train/<SCENARIO>_train.csv, <raw_root>/val/<SCENARIO>_val.csv.
  # Default: the simulator's output. With the licensed dataset, point this at its root (e.g. data/INTERACTION-Dataset-DR-v1_2).
  raw_root: data/raw/simulated
  maps_dir: data/maps
  samples_dir: data/samples

simulate:
  out_dir: data/raw/simulated   # where the simulator writes; never the licensed data's root
  seed: 0
  profile: default          # default (small, fast) | paper (Table I's training-sample counts)
  profiles:
    default:
      train_samples: {MA: 320, FT: 320, LN: 320, ZS2: 320, OF: 320, EP0: 320, GL: 320, ZS0: 320}
      val_cases: {MA: 60, FT: 60, LN: 60, ZS2: 60, OF: 60, EP0: 60, GL: 60, ZS0: 60}
    paper:
      train_samples: {MA: 33456, FT: 66256, LN: 3400, ZS2: 15400, OF: 7904, EP0: 9136, GL: 81640, ZS0: 35512}
      val_cases: {MA: 1178, FT: 2452, LN: 238, ZS2: 1043, OF: 568, EP0: 556, GL: 3050, ZS0: 1084}

preprocess:
  raster_resolution: 1.0    # metres per raster pixel; extent lateral [-23, 23] m x longitudinal [-12, 75] m
  max_agents: 12            # agent slots per sample: the target, then its 11 nearest neighbours at t_c
  max_targets_per_case: 8   # train split; val split has one target per case
  seed: 0                   # deterministic choice of train targets when a case has more than max_targets_per_case
