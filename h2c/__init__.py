"""H2C method core (torch only, no file I/O): buffers, per-sample gradients, replay loss, learner."""
