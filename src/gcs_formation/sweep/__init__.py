"""Sweeps (issue 13 part 3): many kinematic simulations of one mission, over grids and seeded random
draws of its parameters, on local processes or a Dask cluster, into one table and summary plots.

spec (the spec file -> `SweepSpec`, each run's values), run (one run -> its figures, where it runs),
engine (this process, local processes, Dask; the progress line), results (results.csv, sweep.json),
plots (summary PNGs), command (`gcs-formation sweep`). docs/notes-sweep.md has the design.
"""
