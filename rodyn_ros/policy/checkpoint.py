"""The `policy` checkpoint kind (beside model/checkpoint_kinds.py's tokenizer, world_model and mask_net): a
`checkpoint.save` file pair whose sidecar holds the PolicyConfig (how to build the module), the training
run's config and what the policy observes (point-cloud recipe, action space, task); the normalizers are
module buffers, so they travel in the tensors. Loading validates the sidecar and compares a meta-device
build with the tensor header before anything is allocated, as the other kinds do.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from ..config import to_dict
from ..model import checkpoint as ckpt
from .model import PointCloudPolicy, PolicyConfig

POLICY = 'policy'


def save_policy(prefix: str | Path, policy: PointCloudPolicy, run_config: dict[str, Any],
                observation: dict[str, Any], extra: dict[str, Any] | None = None) -> Path:
    """observation: what eval needs to rebuild the inputs (see train.observation_info)."""
    config = {'model': to_dict(policy.cfg), 'run': run_config, 'observation': observation}
    tensors = {f'model.{k}': v for k, v in policy.state_dict().items()}
    return ckpt.save(prefix, POLICY, config, tensors, extra)


def load_policy(prefix: str | Path, device: torch.device | str = 'cpu'
                ) -> tuple[PointCloudPolicy, dict[str, Any]]:
    """(policy in eval mode, sidecar metadata: its config's `observation`, `run` and the `extra`)."""
    meta = ckpt.read_meta(prefix, POLICY)
    cfg = ckpt.config_of(PolicyConfig, meta, prefix, 'model')
    if not isinstance(meta['config'].get('observation', {}), dict):
        raise ckpt.CheckpointError(f'{prefix}: config "observation" must be a mapping')
    ckpt.check_header(prefix, {'model.': lambda: PointCloudPolicy(cfg)})
    meta, tensors = ckpt.load(prefix, POLICY)
    policy = PointCloudPolicy(cfg)
    ckpt.load_into(policy, tensors, 'model.')
    return policy.to(device).eval(), meta
