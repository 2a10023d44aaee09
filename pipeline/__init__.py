"""Everything around the H2C core: data, maps, simulator, samples, model, learners, runs, reports."""
