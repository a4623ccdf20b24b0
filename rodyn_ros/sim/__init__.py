"""Meta-World 2.5D demonstrations (`rodyn sim`): exact depth and masks for training, evaluation and bags.

Needs the optional `[sim]` extra (metaworld, mujoco) and an offscreen GL backend (EGL or OSMesa).
"""
