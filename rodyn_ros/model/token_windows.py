"""Clip windows as the transformer sees them: token ids, transition actions and masks, rewards.

What `rodyn train-ar` computes once per window and caches, and what evaluation (e.g. the reward head's
teacher-forced reading) recomputes the same way; kept here so that evaluation never imports training code.
"""
from __future__ import annotations

import numpy as np
import torch
from tqdm import tqdm

from ..data.clip_dataset import ClipDataset
from ..runtime import collate, to_device
from .rollout import ee_state, pooled_mask
from .tokenizer import Tokenizer

WINDOW_KEYS = ['rgb', 'depth', 'robot_mask', 'robot_mask_valid', 'ee_pose', 'gripper', 'action']


@torch.no_grad()
def encode_windows(tok: Tokenizer, ds: ClipDataset, mask_size: int, batch: int, device, progress: bool, desc: str
            ) -> dict[str, np.ndarray]:
    """Windows -> context / dynamic token ids, the actions a_t, the pooled masks m_t that go into [S_t] (observed
    for context frames, the tokenizer's reconstruction for future frames: what a rollout feeds back) and the
    rewards where the windows have them; for the shift predictor the EE state of frame 0 and, with object_code,
    the reference's object layer pooled like the masks."""
    t0 = ds.context_frames
    has_reward = 'reward' in ds.keys
    out: dict[str, list[np.ndarray]] = {k: [] for k in ('ctx', 'dyn', 'actions', 'masks', 'rewards', 'state0',
                                                        'layers')}
    bar = tqdm(total=len(ds), desc=desc, unit='win', disable=not progress)
    for start in range(0, len(ds), batch):
        items = [ds[i] for i in range(start, min(start + batch, len(ds)))]
        b = to_device(collate(items), device)
        inputs = tok.prepare(b)
        enc, memory = tok.encode_context({m: v[:, :t0] for m, v in inputs.items()})
        dyn = tok.encode_dynamics({m: v[:, t0:] for m, v in inputs.items()}, memory)
        rec = tok.to_physical(tok.decode_dynamics(dyn.z_q, memory, shift=dyn.shift))
        ctx_masks = pooled_mask(b['robot_mask'][:, :t0], b['robot_mask_valid'][:, :t0], mask_size)
        fut_masks = (pooled_mask(rec['mask'], None, mask_size) if 'mask' in rec else
                     pooled_mask(b['robot_mask'][:, t0:], b['robot_mask_valid'][:, t0:], mask_size))
        masks = torch.cat([ctx_masks, fut_masks], 1)[:, :-1]           # m_t of frames 0..T-2
        out['ctx'].append(enc.ids.cpu().numpy().astype(np.int16))
        out['dyn'].append(dyn.ids.cpu().numpy().astype(np.int16))
        out['actions'].append(b['action'][:, :-1].cpu().numpy().astype(np.float32))   # a_t, t = 0..T-2
        out['masks'].append((masks.cpu().numpy() * 255).round().astype(np.uint8))
        out['state0'].append(ee_state(b['ee_pose'][:, 0], b['gripper'][:, 0]).cpu().numpy().astype(np.float32))
        if tok.cfg.object_code:
            layer = torch.sigmoid(tok.object_layer(memory).float())[:, None]     # (B, 1, 1, H, W)
            out['layers'].append((pooled_mask(layer[:, :, 0], None, mask_size)[:, 0].cpu().numpy() * 255)
                                 .round().astype(np.uint8))
        if has_reward:
            out['rewards'].append(b['reward'][:, :-1].cpu().numpy().astype(np.float32))
        bar.update(len(items))
    bar.close()
    if not out['ctx']:
        raise ValueError(f'no windows of {ds.window} frames in the {desc} split')
    return {k: np.concatenate(v) for k, v in out.items() if v}


def batch_from(arrays: dict[str, np.ndarray], idx: np.ndarray, device) -> dict[str, torch.Tensor]:
    b = {'ctx_ids': torch.from_numpy(arrays['ctx'][idx].astype(np.int64)),
         'dyn_ids': torch.from_numpy(arrays['dyn'][idx].astype(np.int64)),
         'actions': torch.from_numpy(arrays['actions'][idx]),
         'masks': torch.from_numpy(arrays['masks'][idx].astype(np.float32) / 255.0)}
    if 'rewards' in arrays:
        b['rewards'] = torch.from_numpy(arrays['rewards'][idx])
    if 'state0' in arrays:
        b['state0'] = torch.from_numpy(arrays['state0'][idx])
    if 'layers' in arrays:
        b['layers'] = torch.from_numpy(arrays['layers'][idx].astype(np.float32) / 255.0)
    return to_device(b, device)
