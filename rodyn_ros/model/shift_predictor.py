"""The object's coded shift predicted from what the transition token sees (`model.shift_predictor`).

With the tokenizer's object_code, two of a future frame's tokens code how far the object layer has moved since
the reference frame. Predicting them from the sequence alone, the transformer must learn from its tokens where the
object is, where the gripper is and when the one pushes or carries the other; 900 steps of it got 66% of the
shift tokens right, against 52% for "never moves" (docs/model.md "A coded shift").

The shift predictor takes that geometry as input instead. For the transition out of frame t it sees, on the
transformer's P_mask grid (mask_size x mask_size): the reference's object layer moved to where the object is
now (the shift so far), the robot mask m_t (what P_mask reads: observed, predicted or rendered) and two
coordinate planes; and as a vector the action a_t, the EE state of frame t, their difference and the object's
previous step. A small dilated conv net (the vector added to every block's features) proposes a step per cell;
the cells are pooled by a learned weight plus the log of the layer's share of the cell, so the cells on the
object decide. The predicted step is added to the shift so far and quantized to the tokenizer's shift values:
those are the frame's code tokens, in place of sampled ones (`RolloutSession`).

`shift_target: total` predicts the shift from the reference itself instead of its step: the net then sees the
reference's layer where it was, the mask of the reference frame beside m_t, and as a vector a_t, the reference's
EE state and the EE's displacement since it. Each frame is predicted on its own (no sum of steps to drift, no
teacher forcing), and the encoder's frame-to-frame jitter is no longer a target.

It is trained on the token cache's windows by a smooth L1 in pixels (`shift_loss`), 'step' teacher-forced (the
shift so far is the encoder's); `rodyn train-ar --set train.shift_only=true` trains it alone on a frozen
transformer, at a small fraction of a transformer step's cost.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .tokenizer import move_layer

DILATIONS = (1, 2, 4, 1)     # receptive field of 17 cells: contact, and where the gripper comes from
MIN_LAYER_PX = 4.0           # a layer under this many pixels (at the frame's resolution) is no object: no step
SHIFT_TARGETS = ('step', 'total')


class ShiftPredictor(nn.Module):
    def __init__(self, action_dim: int, width: int, target: str = 'step'):
        super().__init__()
        if target not in SHIFT_TARGETS:
            raise ValueError(f'shift target {target!r} is not one of {SHIFT_TARGETS}')
        self.target = target
        total = target == 'total'
        self.vector = nn.Sequential(nn.Linear(3 * action_dim + (0 if total else 2), width), nn.SiLU(),
                                    nn.Linear(width, width * len(DILATIONS)))
        self.stem = nn.Conv2d(5 if total else 4, width, 3, padding=1)   # + the reference's mask (total)
        self.blocks = nn.ModuleList(nn.Conv2d(width, width, 3, padding=d, dilation=d) for d in DILATIONS)
        self.proposal = nn.Conv2d(width, 3, 1)
        nn.init.zeros_(self.proposal.weight)     # starts as "the object does not move"
        nn.init.zeros_(self.proposal.bias)

    def forward(self, layer: torch.Tensor, mask: torch.Tensor, vector: torch.Tensor,
                ref_mask: torch.Tensor | None = None) -> torch.Tensor:
        """layer, mask (and ref_mask, 'total' only): (B, S, S) in [0, 1]; vector: `step_vector` / `total_vector`
        (B, V) -> the step, or the total shift, (B, 2) in pixels."""
        dtype = self.stem.weight.dtype
        b, s = layer.shape[0], layer.shape[-1]
        axis = (torch.arange(s, device=layer.device, dtype=dtype) + 0.5) / s * 2 - 1
        yy, xx = torch.meshgrid(axis, axis, indexing='ij')
        planes = [layer.to(dtype), mask.to(dtype)]
        if self.target == 'total':
            if ref_mask is None:
                raise ValueError("a 'total' shift predictor needs the reference frame's mask")
            planes.append(ref_mask.to(dtype))
        x = torch.stack([*planes, xx.expand(b, s, s), yy.expand(b, s, s)], 1)
        film = self.vector(vector.to(dtype)).view(b, len(DILATIONS), -1)
        x = F.silu(self.stem(x))
        for i, blk in enumerate(self.blocks):
            x = x + F.silu(blk(x + film[:, i, :, None, None]))
        o = self.proposal(x).float()                                            # (B, 3, S, S)
        lw = layer.float()
        w = torch.softmax((o[:, 2] + torch.log(lw + 1e-4)).flatten(1), dim=1)
        return (w[:, None] * o[:, :2].flatten(2)).sum(-1)


def step_vector(action: torch.Tensor, state: torch.Tensor, prev_step_px: torch.Tensor, mean: torch.Tensor,
                std: torch.Tensor, delta_std: torch.Tensor) -> torch.Tensor:
    """The predictor's vector input: a_t and the EE state of frame t normalized like P_act's input, their
    difference in units of its training spread, and the object's previous step (pixels / 4)."""
    a, st = action.float(), state.float()
    return torch.cat([(a - mean) / std, (st - mean) / std, (a - st) / delta_std, prev_step_px.float() / 4], -1)


def total_vector(action: torch.Tensor, ref_state: torch.Tensor, mean: torch.Tensor, std: torch.Tensor,
                 delta_std: torch.Tensor) -> torch.Tensor:
    """'total': a_t and the reference frame's EE state normalized like P_act's input, and the EE's displacement
    since the reference in units of its training spread."""
    a, ref = action.float(), ref_state.float()
    return torch.cat([(a - mean) / std, (ref - mean) / std, (a - ref) / delta_std], -1)


def layer_present(layer: torch.Tensor, resolution: int) -> torch.Tensor:
    """(B, S, S) pooled layers -> (B,) bool: the layer covers at least MIN_LAYER_PX pixels of the frame."""
    cell_px = (resolution / layer.shape[-1]) ** 2
    return layer.float().sum((-2, -1)) * cell_px >= MIN_LAYER_PX


def moved(layer: torch.Tensor, shift_px: torch.Tensor, resolution: int) -> torch.Tensor:
    """(B, S, S) layer moved by shift_px (B, 2: x, y; its content moves by +shift) at the frame's `resolution`."""
    pull = (-shift_px.float() / (resolution / 2))[:, :, None, None].expand(-1, -1, *layer.shape[-2:])
    return move_layer(layer.float()[:, None], pull)[:, 0]


def codes_to_px(codes: torch.Tensor, values: list[float]) -> torch.Tensor:
    """object_code indices (..., 2) -> the shift in pixels (..., 2)."""
    return codes.new_tensor(values, dtype=torch.float32)[codes]


def transition_states(actions: torch.Tensor, state0: torch.Tensor) -> torch.Tensor:
    """The EE state of each transition's frame: (B, T-1, A) actions a_t = state[t+1] and the state of frame 0
    (B, A) -> (B, T-1, A) state[t]."""
    return torch.cat([state0[:, None].float(), actions[:, :-1].float()], 1)


def training_predictions(predictor: ShiftPredictor, layer: torch.Tensor, masks: torch.Tensor, actions: torch.Tensor,
                         state0: torch.Tensor, shift_px: torch.Tensor, t0: int, resolution: int, mean: torch.Tensor,
                         std: torch.Tensor, delta_std: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Every future frame's prediction and its target, both (B, K, 2) pixels: 'step' teacher-forced (frame k's
    step given the encoder's shift after frame k - 1), 'total' the shift itself.

    layer (B, S, S): the reference's pooled object layer; masks (B, T-1, S, S) and actions (B, T-1, A): the
    transitions' m_t and a_t (the token cache's); state0 (B, A): frame 0's EE state; shift_px (B, K, 2): the
    encoder's coded shifts."""
    b, k = shift_px.shape[:2]
    states = transition_states(actions, state0)
    acts = actions[:, t0 - 1:t0 - 1 + k]
    m = masks[:, t0 - 1:t0 - 1 + k]
    flat = lambda v: v.flatten(0, 1)   # noqa: E731
    if predictor.target == 'total':
        ref_state = states[:, t0 - 1:t0].expand(-1, k, -1)
        ref_mask = masks[:, t0 - 1:t0].expand(-1, k, -1, -1)
        layers = layer.repeat_interleave(k, 0)
        pred = predictor(layers, flat(m), total_vector(flat(acts), flat(ref_state), mean, std, delta_std),
                         ref_mask=flat(ref_mask))
        target = shift_px
    else:
        zero = shift_px.new_zeros(b, 1, 2)
        so_far = torch.cat([zero, shift_px[:, :-1]], 1)                         # before frame k
        prev_step = torch.cat([zero, so_far[:, 1:] - so_far[:, :-1]], 1)        # the step into frame k - 1
        layers = moved(layer.repeat_interleave(k, 0), flat(so_far), resolution)
        vec = step_vector(flat(acts), flat(states[:, t0 - 1:t0 - 1 + k]), flat(prev_step), mean, std, delta_std)
        pred = predictor(layers, flat(m), vec)
        target = shift_px - so_far
    pred = pred * layer_present(layers, resolution)[:, None]
    return pred.view(b, k, 2), target


def predicted_shift(pred: torch.Tensor, target: torch.Tensor, shift_px: torch.Tensor, target_kind: str) -> torch.Tensor:
    """`training_predictions`' output as the shift it gives each frame (B, K, 2) pixels ('step': the encoder's
    shift so far plus the predicted step)."""
    return pred if target_kind == 'total' else shift_px - target + pred


def shift_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Smooth L1 on the step in pixels (quadratic under 0.5 px): a still object's step is exactly 0, and a few
    large steps (an object dropped or knocked over) do not dominate."""
    return F.smooth_l1_loss(pred.float(), target.float(), beta=0.5)
