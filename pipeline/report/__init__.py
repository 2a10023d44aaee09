"""Reports: aggregation over seeds, the paper's tables and figures, the h2c-report CLI."""
