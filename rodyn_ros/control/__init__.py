"""Choosing actions through a model: the CEM planner (cem.py) and closed-loop model-predictive control in
Meta-World with the world model, the real simulator or no model at all (mpc.py, `rodyn mpc`)."""
