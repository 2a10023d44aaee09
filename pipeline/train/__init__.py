"""Training: the heatmap predictor, metrics, the continual learners and the run engine."""
