# All knobs of the pipeline. Each DVC stage declares exactly the keys it reads.
# The task stream (the paper's Table I): scenario -> its position T<task>, short name and kind. DVC makes one
# simulate/tracks/preprocess stage per entry; reorder (renumber `task`), remove or add scenarios here (README,
# "Another task stream").
stream:
  DR_USA_Intersection_MA: {task: 1, short: MA, kind: intersection}
  DR_USA_Roundabout_FT: {task: 2, short: FT, kind: roundabout}
  DR_CHN_Roundabout_LN: {task: 3, short: LN, kind: roundabout}
  DR_CHN_Merging_ZS2: {task: 4, short: ZS2, kind: merging}
  DR_DEU_Roundabout_OF: {task: 5, short: OF, kind: roundabout}
  DR_USA_Intersection_EP0: {task: 6, short: EP0, kind: intersection}
  DR_USA_Intersection_GL: {task: 7, short: GL, kind: intersection}
  DR_CHN_Merging_ZS0: {task: 8, short: ZS0, kind: merging}
# Groups (Tables II-III): the number of leading tasks each spans, or their short names (a prefix of the stream).
groups: {I: 5, II: 6, III: 7, IV: 8}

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
  # Simulator knobs (pipeline.sim.simulate.SimConfig; omitted ones keep their defaults there).
  # Poisson arrivals per entry lanelet (1/s), per task: below the capacity of each junction under the
  # simulator's yielding rules (one number for all tasks works too).
  arrival_rate: {MA: 0.045, FT: 0.06, LN: 0.08, ZS2: 0.12, OF: 0.10, EP0: 0.06, GL: 0.05, ZS0: 0.12}
  warmup_s: 40.0            # simulated time before the first case (s)
  max_lateral_accel: 2.5    # curvature speed cap (m/s^2)
  # converging vehicles interact within this distance of a shared lanelet (m): 100 m, so that the second of two
  # converging cars slows gently; 50 m at MA, FT and OF (README, "Limits")
  merge_zone: {MA: 50.0, FT: 50.0, LN: 100.0, ZS2: 100.0, OF: 50.0, EP0: 100.0, GL: 100.0, ZS0: 100.0}
  accept_gap: 3.0           # yielding vehicles wait while a priority vehicle is this close in time (s)
  stop_dwell: 1.0           # standstill at an all-way-stop line (s)
  profiles:
    default:
      train_samples: {MA: 640, FT: 640, LN: 640, ZS2: 640, OF: 640, EP0: 640, GL: 640, ZS0: 640}
      val_cases: {MA: 120, FT: 120, LN: 120, ZS2: 120, OF: 120, EP0: 120, GL: 120, ZS0: 120}
    paper:
      train_samples: {MA: 33456, FT: 66256, LN: 3400, ZS2: 15400, OF: 7904, EP0: 9136, GL: 81640, ZS0: 35512}
      val_cases: {MA: 1178, FT: 2452, LN: 238, ZS2: 1043, OF: 568, EP0: 556, GL: 3050, ZS0: 1084}

preprocess:
  raster_resolution: 2.0    # metres per raster pixel (paper profile: 1.0); extent lateral [-23, 23] m x longitudinal [-12, 75] m
  max_agents: 12            # agent slots per sample: the target, then its 11 nearest neighbours at t_c
  max_targets_per_case: 8   # train split; val split: one target per case, the complete car nearest the agents' centroid at t_c
  seed: 0                   # deterministic choice of train targets when a case has more than max_targets_per_case
                            # (smallest splitmix64 hash of (seed, case_id, track_id); see pipeline/data/samples.py)
  max_off_map_share: 0.05   # a split fails when more of its targets lie off the map's drivable area (tracks of
                            # another scenario?); a check only, not hashed into the samples

train:
  # The paper's protocol (Sec. V), shared by every method: Adam, one pass per task, batch 8.
  runs_dir: runs            # run directories: <runs_dir>/<method>/bs<buffer>/seed<seed>/
  lr: 0.001
  batch_size: 8
  epochs_per_task: 1
  device: auto              # auto (CUDA when available) | cpu | cuda[:i]
  eval_batch_size: 64
  snapshots: [1, 2, 3, 4, 5, 8] # keep the model weights after these many tasks (the case study, Fig. 7)
  threads: 1                # torch CPU threads, fixed so CPU results are reproducible; 2 threads on a busy 2-core machine are ~25x slower

methods:
  # Each method's own settings (exactly those its learner declares: `h2c-report methods`); a run stage depends on
  # its method's entry only (editing der reruns der's runs).
  # alpha: weight of the replay term (DER: logit MSE; H2C: separation-buffer replay); beta: DER++'s replayed
  # task loss, H2C's completion-buffer replay; compare: B, memory samples each new sample's gradient is
  # compared with (GSS, H2C); replay_batch: memory samples replayed per step (A-GEM: the reference sample).
  vanilla: {}
  joint: {}
  er: {replay_batch: 8}
  der: {alpha: 1.0, replay_batch: 8}
  derpp: {alpha: 1.0, beta: 1.0, replay_batch: 8}
  agem: {replay_batch: 8}
  gss: {compare: 8, replay_batch: 8}
  h2c: {alpha: 1.0, beta: 1.0, compare: 8, replay_batch: 8}
  h2c_sp_only: {alpha: 1.0, beta: 1.0, compare: 8, replay_batch: 8}
  h2c_cp_only: {alpha: 1.0, beta: 1.0, compare: 8, replay_batch: 8}
  ewc: {penalty: 100.0, gamma: 1.0}  # online EWC: penalty (lambda) / 2 * sum F (theta - theta*)^2; gamma: Fisher decay
  lwf: {alpha: 1.0}                  # LwF: alpha * logit MSE to the model frozen at the last task end

sweep:
  # Which runs the reports need; dvc.yaml makes one train stage per combination.
  seeds: [0, 1, 2]          # the paper reports mean/std over 10 runs
  main_buffer: 200          # Tables II-III, Figs. 6-8 (total memory; H2C: |M_sp| = |M_cp| = half)
  methods: [agem, der, gss, h2c]          # at main_buffer, and at every size of buffer_sizes (Table IV, Fig. 9)
  buffer_sizes: [100, 200, 400]           # Table IV / Fig. 9; must include main_buffer
  extra_methods: [er]       # extra table rows (below a rule), at main_buffer; paper profile: er, derpp, h2c_sp_only, h2c_cp_only
  # Methods without memory run once per seed (run directory bs0): vanilla and joint frame the tables (always run),
  # any other is an extra row. `h2c-report methods` lists every registered method and whether it has memory.
  memory_free: [vanilla, joint, ewc, lwf]

model:
  # Heatmap predictor (pipeline/train/model.py); read by ModelConfig.from_params. Loss/decoding constants of the
  # paper (focal alpha 2, beta 4, sigma 0.6 m, 6 endpoints, 7x7 NMS) are constants in pipeline/train/model.py.
  channels: 8        # conv width at the raster resolution, doubled at each coarser level
  depth: 3           # stride-2 levels of the U-Net
  agent_hidden: 64   # agent encoder / context width
  groups: 4          # GroupNorm groups (must divide channels); no BatchNorm (torch.func per-sample grads)

report:
  confidence: 0.95          # paired t interval over seeds: the best of a column is marked beyond seed noise when
                            # the interval of (runner-up - best) excludes 0
  case_study:               # Fig. 7: one test case of each of these tasks, as the paper (T1 and T2) ...
    tasks: [MA, FT]
    after: [1, 2, 3, 4, 5]  # ... after learning each of Group I's tasks (each must be in train.snapshots)
    min_travel: 15.0        # the first test case (val file order) whose target travels at least this far (m) in 3 s
    methods: [vanilla, h2c] # at sweep.main_buffer (vanilla: no memory), seed sweep.seeds[0]

dask:
  # `h2c-stage sweep` only (no stage reads this section; changing it reruns nothing). On a Dask worker started
  # with `--resources GPU=<n>`, up to n x runs_per_gpu runs at a time each take a share of a GPU (the small default
  # model leaves most of a GPU idle); the worker's other runs, and every run on a CPU-only worker, use the CPU.
  runs_per_gpu: 4
