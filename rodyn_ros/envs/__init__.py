"""Gymnasium environments over the world model (needs the `gym` extra: pip install -e ".[gym]")."""
from .world_model_env import (
    DEPTH_INVALID,
    MetaWorldDeltaAction,
    MetaWorldDeltaVectorAction,
    WorldModelEnv,
    WorldModelVectorEnv,
    delta_to_absolute,
)

__all__ = ['DEPTH_INVALID', 'MetaWorldDeltaAction', 'MetaWorldDeltaVectorAction', 'WorldModelEnv',
           'WorldModelVectorEnv', 'delta_to_absolute']
