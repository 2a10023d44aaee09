# Pipeline: simulate (default data) -> preprocess (Parquet samples with map rasters) -> reference and train
# (one stage per run: method x buffer x seed, from params.yaml `sweep`) -> aggregate (reports/).
# Every stage declares exactly the params it reads: a run depends on its own method's entry `methods.<m>`.
stages:
  simulate:
    foreach: ${stream}
    do:
      cmd: python -m pipeline.stages.simulate --scenario ${key}
      deps:
        - pipeline/sim/config.py
        - pipeline/sim/tables.py
        - pipeline/sim/traffic.py
        - pipeline/sim/simulate.py
        - pipeline/sim/routes.py
        - pipeline/sim/geometry.py
        - pipeline/data/maps.py
        - pipeline/data/interaction.py
        - pipeline/io.py
        - pipeline/stages/simulate.py
        - pipeline/tasks.py
        - pipeline/runenv.py
        - ${data.maps_dir}/${key}.osm
      params:
        - stream.${key}.short
        - data.maps_dir
        - simulate
      outs:
        - ${simulate.out_dir}/train/${key}_train.csv
        - ${simulate.out_dir}/val/${key}_val.csv
        - ${simulate.out_dir}/routes/${key}.json

  tracks:
    # Fig. 5, the scenarios: one figure per scenario, the training tracks over the map, coloured by speed (reports/tracks/).
    foreach: ${stream}
    do:
      cmd: python -m pipeline.stages.tracks --scenario ${key}
      deps:
        - pipeline/report/tracks.py
        - pipeline/sim/quality.py
        - pipeline/sim/geometry.py
        - pipeline/sim/routes.py
        - pipeline/stages/tracks.py
        - pipeline/tasks.py
        - ${data.maps_dir}/${key}.osm
        - ${data.raw_root}/train/${key}_train.csv
      params:
        - stream
        - data.raw_root
        - data.maps_dir
      outs:
        - reports/tracks/${key}.png:
            cache: false

  preprocess:
    foreach: ${stream}
    do:
      cmd: python -m pipeline.stages.preprocess --scenario ${key}
      deps:
        - pipeline/data/interaction.py
        - pipeline/data/samples.py
        - pipeline/data/raster.py
        - pipeline/data/frames.py
        - pipeline/data/maps.py
        - pipeline/stages/preprocess.py
        - pipeline/tasks.py
        - pipeline/runenv.py
        - ${data.raw_root}/train/${key}_train.csv
        - ${data.raw_root}/val/${key}_val.csv
        - ${data.maps_dir}/${key}.osm
      params:
        - stream.${key}.short
        - data
        - preprocess
      outs:
        - ${data.samples_dir}/train/${key}.parquet
        - ${data.samples_dir}/val/${key}.parquet

  reference:
    cmd: python -m pipeline.stages.reference --out ${train.runs_dir}/reference/metrics.json
    deps:
      - pipeline/train/reference.py
      - pipeline/train/metrics.py
      - pipeline/data/loader.py
      - pipeline/stages/reference.py
      - pipeline/tasks.py
      - pipeline/metric.py
      - pipeline/runenv.py
      - ${data.samples_dir}/val
      - ${data.samples_dir}/train
    params:
      - stream
      - data.samples_dir
    metrics:
      - ${train.runs_dir}/reference/metrics.json:
          cache: false

  # Replay methods at every buffer size (Tables II-IV, Figs. 6, 8, 9).
  train:
    matrix:
      method: ${sweep.methods}
      buffer: ${sweep.buffer_sizes}
      seed: ${sweep.seeds}
    cmd: python -m pipeline.stages.train --method ${item.method} --buffer-size ${item.buffer} --seed ${item.seed} --restart-stale
    deps: &train_deps
      - h2c
      - pipeline/train/model.py
      - pipeline/train/metrics.py
      - pipeline/train/run.py
      - pipeline/train/learners
      - pipeline/data/loader.py
      - pipeline/stages/train.py
      - pipeline/tasks.py
      - pipeline/metric.py
      - pipeline/runenv.py
      - ${data.samples_dir}/train
      - ${data.samples_dir}/val
    params:
      - stream
      - groups
      - data.samples_dir
      - model
      - train
      - methods.${item.method}
    metrics:
      - ${train.runs_dir}/${item.method}/bs${item.buffer}/seed${item.seed}/metrics.json:
          cache: false
      - ${train.runs_dir}/${item.method}/bs${item.buffer}/seed${item.seed}/buffer.json:
          cache: false
      - ${train.runs_dir}/${item.method}/bs${item.buffer}/seed${item.seed}/run.json:
          cache: false
    outs:
      - ${train.runs_dir}/${item.method}/bs${item.buffer}/seed${item.seed}/snapshots

  # Extra rows of the tables (below a rule), at the main buffer size.
  train-extra:
    matrix:
      method: ${sweep.extra_methods}
      seed: ${sweep.seeds}
    cmd: python -m pipeline.stages.train --method ${item.method} --buffer-size ${sweep.main_buffer} --seed ${item.seed} --restart-stale
    deps: *train_deps
    params:
      - stream
      - groups
      - data.samples_dir
      - model
      - train
      - methods.${item.method}
    metrics:
      - ${train.runs_dir}/${item.method}/bs${sweep.main_buffer}/seed${item.seed}/metrics.json:
          cache: false
      - ${train.runs_dir}/${item.method}/bs${sweep.main_buffer}/seed${item.seed}/buffer.json:
          cache: false
      - ${train.runs_dir}/${item.method}/bs${sweep.main_buffer}/seed${item.seed}/run.json:
          cache: false
    outs:
      - ${train.runs_dir}/${item.method}/bs${sweep.main_buffer}/seed${item.seed}/snapshots

  # Methods without memory (params.yaml sweep.memory_free: Vanilla, Joint and the regularisation rows), once per seed.
  train-nomem:
    matrix:
      method: ${sweep.memory_free}
      seed: ${sweep.seeds}
    cmd: python -m pipeline.stages.train --method ${item.method} --buffer-size 0 --seed ${item.seed} --restart-stale
    deps: *train_deps
    params:
      - stream
      - groups
      - data.samples_dir
      - model
      - train
      - methods.${item.method}
    metrics:
      - ${train.runs_dir}/${item.method}/bs0/seed${item.seed}/metrics.json:
          cache: false
      - ${train.runs_dir}/${item.method}/bs0/seed${item.seed}/buffer.json:
          cache: false
      - ${train.runs_dir}/${item.method}/bs0/seed${item.seed}/run.json:
          cache: false
    outs:
      - ${train.runs_dir}/${item.method}/bs0/seed${item.seed}/snapshots

  # Tables, figures and reports/README.md from the runs that params.yaml `sweep` lists.
  aggregate:
    cmd: python -m pipeline.stages.aggregate
    deps:
      - pipeline/report/results.py
      - pipeline/report/tables.py
      - pipeline/report/stats.py
      - pipeline/report/claims.py
      - pipeline/report/figures.py
      - pipeline/report/tracks.py
      - pipeline/report/aggregate.py
      - pipeline/train/model.py
      - pipeline/train/run.py
      - pipeline/train/metrics.py
      - pipeline/data/loader.py
      - pipeline/data/frames.py
      - pipeline/stages/aggregate.py
      - pipeline/tasks.py
      - pipeline/metric.py
      - data/paper_results.json
      - ${data.maps_dir}
      - ${train.runs_dir}
      - ${data.samples_dir}/val
    params:
      - stream
      - groups
      - sweep
      - report
      - data
      - simulate.out_dir
      - simulate.profile
      - simulate.seed
      - preprocess.raster_resolution
      - train
      - model
    metrics:
      - reports/metrics.json:
          cache: false
    plots:
      - reports/plots:
          cache: false
      - reports/figures:
          cache: false
    outs:
      - reports/runs.csv:
          cache: false
      - reports/sweep.json:
          cache: false
      - reports/README.md:
          cache: false

# `dvc plots show` / `dvc plots diff`: tidy CSVs of reports/plots (one column per method).
plots:
  - Per-task FDE after all tasks (m, mean over seeds; Fig. 8):
      template: linear
      x: task_index
      y:
        reports/plots/per_task_fde.csv: ${sweep.methods}
        reports/plots/per_task_fde_baselines.csv: [vanilla, joint, cv]
  - Per-task MR after all tasks (%, mean over seeds; Fig. 8):
      template: linear
      x: task_index
      y:
        reports/plots/per_task_mr.csv: ${sweep.methods}
        reports/plots/per_task_mr_baselines.csv: [vanilla, joint, cv]
  - Group IV MR-BWT by buffer size (%, mean over seeds; Fig. 9):
      template: linear
      x: buffer_size
      y:
        reports/plots/bwt_by_buffer_mr.csv: ${sweep.methods}
  - Group IV FDE-BWT by buffer size (m, mean over seeds; Table IV):
      template: linear
      x: buffer_size
      y:
        reports/plots/bwt_by_buffer_fde.csv: ${sweep.methods}
  - Memory slots holding T1 samples after each task (main buffer, mean over seeds):
      template: linear
      x: after_task
      y:
        reports/plots/memory_t1_slots.csv: ${sweep.methods}
