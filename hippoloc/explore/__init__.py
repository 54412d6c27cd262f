"""Field exploration (issue 10: GMRF beliefs, path-integral control, fleets, baselines) and
the Monte Carlo campaigns that run many seeded simulations on Dask (campaigns.py)."""
