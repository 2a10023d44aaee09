# The default profile (a fresh clone's `make repro`; its measured time: README, "Quick start"): `h2c-stage profile default`.
simulate:
  profile: default               # params.yaml simulate.profiles.default: training samples and test cases per task
preprocess:
  raster_resolution: 2.0         # 23 x 44 pixels: ~2.3x cheaper steps than 1 m
sweep:
  seeds: [0, 1, 2]
  main_buffer: 200
  methods: [agem, der, gss, h2c]
  buffer_sizes: [100, 200, 400]
  extra_methods: [er]
  memory_free: [vanilla, joint, ewc, lwf]
