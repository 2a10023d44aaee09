"""``h2c-stage sweep``: every stale training stage of the DVC pipeline at once, on Dask workers.

* :mod:`pipeline.sweep.stale`: which stages are stale and what they run, from DVC itself;
* :mod:`pipeline.sweep.engine`: the worker-side task (one stage command in its run directory) and the
  driver (submission, retries on a lost worker, one ``dvc commit`` per finished run, the summary);
* :mod:`pipeline.sweep.view`: the driver's live view (a line per event when stdout is not a terminal).
"""
