# Pipeline: simulate (default data) -> preprocess (Parquet samples with map rasters).
# One stage per scenario (foreach over params.yaml `scenarios`); each declares exactly the params it reads.
stages:
  simulate:
    foreach: ${scenarios}
    do:
      cmd: python -m pipeline.stages.simulate --scenario ${item}
      deps:
        - pipeline/sim/simulate.py
        - pipeline/sim/routes.py
        - pipeline/data/maps.py
        - pipeline/data/interaction.py
        - pipeline/stages/simulate.py
        - ${data.maps_dir}/${item}.osm
      params:
        - data.maps_dir
        - simulate
      outs:
        - ${simulate.out_dir}/train/${item}_train.csv
        - ${simulate.out_dir}/val/${item}_val.csv

  preprocess:
    foreach: ${scenarios}
    do:
      cmd: python -m pipeline.stages.preprocess --scenario ${item}
      deps:
        - pipeline/data/interaction.py
        - pipeline/data/samples.py
        - pipeline/data/raster.py
        - pipeline/data/frames.py
        - pipeline/data/maps.py
        - pipeline/stages/preprocess.py
        - ${data.raw_root}/train/${item}_train.csv
        - ${data.raw_root}/val/${item}_val.csv
        - ${data.maps_dir}/${item}.osm
      params:
        - data.raw_root
        - data.maps_dir
        - data.samples_dir
        - preprocess
      outs:
        - ${data.samples_dir}/train/${item}.parquet
        - ${data.samples_dir}/val/${item}.parquet
