"""Reinforcement learning with the world model as a learned simulator: a DrQ-v2-style agent, episodic pixel
replay, and the MBPO-style loop of `rodyn mbrl` (needs the `sim` and `gym` extras)."""
