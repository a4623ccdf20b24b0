"""The static scene behind the arm, for the dynamics decoder's blend (`TokenizerConfig.scene_plate`).

A future frame is `g * ref + (1 - g) * new`, with the newest context frame as `ref`. Where the arm was in that
frame and has moved away, `ref` holds the arm: a gate that copies it there draws a crisp ghost arm at its
context position (docs/model.md "The place the arm left"). The scene plate is what that place shows without
the arm: the context frames' own pixels where the arm was not (the newest such frame first), and, where the
arm covered a pixel in every context frame, the plate filled in from its neighbours (a diffusion fill: the
table or the wall beside the arm, not the object it may hide). The decoder swaps the plate into its reference
wherever the reference frame shows the arm and the frame it draws does not. Pure tensor functions.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

ARM_THRESHOLD = 0.5   # a context pixel with a mask above this (where the mask is present) is arm
# The modalities whose reference is swapped where the arm's place comes from the decoded mask; where it is
# known (a mask rendered from the arm's model) every modality is. Colour only: swapping depth too cost held-out
# AbsRel (0.0429 -> 0.0461 on 12 windows of the shipped default; docs/model.md "The place the arm left"). Where
# the decoded mask calls a pixel free that is still arm, the table's depth behind a near arm is a larger relative
# error than the ghost's, and the depth gate copies the arm's old depth less than the colour gate its colour.
SWAPPED = ('rgb',)
# Where the object layer, moved by this frame's shift, stands, the moved object is drawn from the warped
# reference, and the plate must not paint the table over it: the swap is scaled by 1 - min(1, OBJECT_GUARD x the
# moved layer), so a layer at a quarter of full strength already keeps the plate out. Without it, an object that
# moves into the place the arm left (lifted, carried) was erased: on long held-out windows moved objects fell
# from 17.2 to 13.9 dB after the first slide; 16.2 dB with a guard of 1, 16.6 with 4 (docs/model.md).
OBJECT_GUARD = 4.0
# The place the object left (object_motion: its layer where it was, less the layer moved by the frame's shift)
# can show the scene too, in the modalities of OBJECT_SWAPPED: the model's own shift places it, not the decoded
# arm mask, and a still object (no shift) is never touched; the plate fills the layer above OBJECT_HOLE from its
# neighbours. Off (): in depth it gave validation AbsRel 0.0337 -> 0.0332, but imagined demos with it trained
# worse hammer policies (imagined hammer 9/100 against 27/100 over two policy seeds, with the guard and the
# arm-free moved object on too); in colour it cost moved objects 0.3 / 0.5 dB (docs/model.md "An object and the
# plate"). On, the object layer is computed at encode time, and a scores-only rollout's masks then differ from a
# full one's by ~1e-10 (test_plan_scoring compares them exactly).
OBJECT_SWAPPED: tuple[str, ...] = ()
OBJECT_HOLE = 0.25


def fill_holes(values: torch.Tensor, known: torch.Tensor, max_iters: int | None = None) -> torch.Tensor:
    """values (B, C, H, W), known (B, 1, H, W) bool -> values with every unknown pixel set to the mean of its
    known 3x3 neighbours, grown one ring per iteration until nothing is unknown (at most max_iters, by default
    the image's larger side). A batch row with no known pixel keeps its values."""
    v, k = values.float(), known.float()
    iters = max(values.shape[-2:]) if max_iters is None else max_iters
    for _ in range(iters):
        if bool((k > 0).all()):
            break
        num = F.avg_pool2d(v * k, 3, 1, 1)
        den = F.avg_pool2d(k, 3, 1, 1)
        new = (den > 0) & (k == 0)
        v = torch.where(new, num / den.clamp_min(1e-6), v)
        k = torch.maximum(k, new.float())
    return v.to(values.dtype)


def scene_plate(frames: dict[str, torch.Tensor], arm: torch.Tensor) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """Context frames per modality (B, T0, C, H, W) and their arm (B, T0, H, W) bool -> the plate per modality
    (B, C, H, W) and whether each of its pixels was seen without the arm (B, 1, H, W) bool (False: filled in).
    Modalities are taken together, so colour and depth of a plate pixel come from the same frame."""
    names = list(frames)
    newest = {m: frames[m][:, -1].clone() for m in names}
    seen = ~arm[:, -1, None]
    for t in range(arm.shape[1] - 2, -1, -1):     # older frames fill what the newer ones had covered
        take = ~seen & ~arm[:, t, None]
        for m in names:
            newest[m] = torch.where(take, frames[m][:, t], newest[m])
        seen = seen | take
    stacked = torch.cat([newest[m] for m in names], dim=1)
    filled = fill_holes(stacked, seen)
    out, c = {}, 0
    for m in names:
        n = newest[m].shape[1]
        out[m] = filled[:, c:c + n]
        c += n
    return out, seen


def plate_holes(arm: torch.Tensor, layer: torch.Tensor | None) -> torch.Tensor:
    """What the plate behind the object must not show: the context frames' arm (B, T0, H, W) bool and
    object_motion's layer of the reference (B, 1, H, W) in [0, 1] above OBJECT_HOLE, in every frame (an older
    frame shows the object about where the newest does)."""
    return arm if layer is None else arm | (layer[:, :1] > OBJECT_HOLE)


def plate_regions(scene_arm: torch.Tensor, arm: torch.Tensor, arm_known: bool, layer: torch.Tensor | None,
                  moved_layer: torch.Tensor | None) -> dict[str, torch.Tensor]:
    """Per modality, where the plate stands in for the blend's reference, (B, 1, H, W) in [0, 1].

    scene_arm: the reference frame's arm; arm: this frame's (its decoded probability, or the known mask with
    arm_known); layer, moved_layer: object_motion's layer of the reference and the layer moved by this frame's
    shift (None without it). The arm left where the reference has it and this frame has not; colour takes that
    (SWAPPED), every modality where the arm is known. The object left where its layer was and the moved layer is
    not, off the arm; depth takes that (OBJECT_SWAPPED). The moved object stays in front of both
    (OBJECT_GUARD)."""
    arm_left = scene_arm * (1 - arm)   # free of the arm by 1 - p (docs/model.md: thresholds did no better)
    guard = 1.0
    obj_left = None
    if moved_layer is not None:
        moved = moved_layer.to(arm_left.dtype)
        guard = 1 - (OBJECT_GUARD * moved).clamp(max=1)
        if layer is not None and OBJECT_SWAPPED:
            obj_left = (layer.to(arm_left.dtype) - moved).clamp(min=0) * (1 - arm)
    out = {}
    for m in ('rgb', 'depth'):
        parts = [p for p, on in ((arm_left, m in SWAPPED or arm_known), (obj_left, m in OBJECT_SWAPPED))
                 if on and p is not None]
        if parts:   # either place left: 1 - (1 - a)(1 - b)
            out[m] = (parts[0] if len(parts) == 1 else 1 - (1 - parts[0]) * (1 - parts[1])) * guard
    return out


def context_arm(mask_inputs: torch.Tensor) -> torch.Tensor:
    """The mask modality's normalized inputs (B, T0, 2, H, W): mask + mask-present flag -> the arm (B, T0, H, W)
    bool; a frame without a mask has no arm pixels (nothing is swapped there)."""
    return (mask_inputs[:, :, 0] > ARM_THRESHOLD) & (mask_inputs[:, :, 1] > 0.5)
