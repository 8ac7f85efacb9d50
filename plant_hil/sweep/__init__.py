"""Sweeps: thousands of offline runs over any scenario field, on dask.distributed (``abs-hil sweep``).

``spec`` reads a sweep spec and expands and validates every point; ``point`` runs one point (a pure function of
its resolved config); ``store`` streams rows to a Parquet dataset and knows which points are stored; ``engine``
runs the points serially or on a Dask cluster; ``report`` draws the figures and writes the worst points out as
scenario files that ``abs-hil run`` / ``abs-hil simulate`` replay.
"""
