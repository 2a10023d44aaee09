# The paper's scale (Sec. V, Table I): `h2c-stage profile paper` writes these keys into params.yaml.
# Expected cost on a 2-core CPU machine: about 230 CPU-hours (see README, "Profiles"); use the sweep executor
# or a cluster. `h2c-stage profile default` restores the default profile.
simulate:
  profile: paper                 # Table I's training-sample counts, the validation splits' case counts
preprocess:
  raster_resolution: 1.0         # 46 x 87 pixels, the heatmap's 0.5 m grid is its 2x sub-pixel read-out
sweep:
  seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]   # the paper's 10 runs
  main_buffer: 2000
  methods: [agem, der, gss, h2c]
  buffer_sizes: [500, 1000, 2000, 4000]
  extra_methods: [er, derpp, h2c_sp_only, h2c_cp_only]
