"""Tokenizer training objective: L1 RGB, L1 on valid depth, BCE + dice mask, VQ commitment, and the optional
perceptual (VGG16 features, weights by path) and adversarial (PatchGAN, hinge) terms.

Pixels inside the robot mask weigh `1 + robot_weight` in the reconstruction terms: with the mask-driven
fusion this makes the tokenizer spend its capacity where the dynamics are. Pixels of the movable objects (the
store's `object_mask`, where it has one) add `object_weight`: they cover 5-364 of a 64x64 frame's 4096 pixels
(docs/sim_tasks.md), so an unweighted loss can draw them blurred or drop them at almost no cost (issue 10).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn


@dataclass
class LossConfig:
    rgb_l1: float = 1.0
    depth_l1: float = 1.0           # on valid pixels, in normalized depth units
    depth_valid_bce: float = 0.1    # the decoder's depth-validity logit
    mask_bce: float = 1.0           # frames with a robot mask only
    mask_dice: float = 0.5
    vq: float = 1.0                 # codebook + commitment (beta inside the quantizer)
    robot_weight: float = 1.0       # extra weight of robot pixels in the reconstruction terms
    object_weight: float = 0.0      # extra weight of movable-object pixels (stores with object_mask only)
    perceptual: float = 0.0         # VGG16 feature loss; needs perceptual_weights
    perceptual_weights: str | None = None   # path to torchvision vgg16 weights (.pth / .safetensors)
    adversarial: float = 0.0        # PatchGAN hinge loss on RGB; off by default at 64x64
    adversarial_start: int = 2000   # step at which the discriminator starts
    content: float = 0.0            # the reconstruction terms again on the reference blend's new content alone
    warp: float = 0.0               # the same terms on the moved reference alone (model.motion; keeps the flow
                                    #   learning where the gate hands a pixel to the new content)
    flow_object: float = 0.0        # L1 (pixels) between the flow on a moved object's pixels and its mask's
                                    #   centroid shift (stores with object_mask; model.motion)
    object_layer: float = 0.0       # BCE + dice of model.object_motion's layer (from the reference frame) against
                                    #   the reference's object mask (stores with object_mask; frames with one)
    object_shift: float = 0.0       # L1 (pixels) of model.object_motion's shift per future frame vs the object
                                    #   mask's centroid shift (0 for a still object; stores with object_mask)
    gate_target: float = 0.0        # BCE supervising model.motion_gate per pixel: open (moved reference) where
                                    #   the warped rgb is nearer the target than the unmoved one, closed where it
                                    #   is farther, by more than gate_margin; undecided pixels do not count
    gate_margin: float = 0.02       # (normalized rgb units, mean over channels) the difference that decides
    gate_keep_exact: bool = False   # gate_target also shuts the gate where the unmoved reference is already
                                    #   within gate_margin of the target (still pixels, a moved object's
                                    #   unchanged interior): a warp can only resample what a copy has exactly

    def __post_init__(self) -> None:
        if self.perceptual > 0 and not self.perceptual_weights:
            raise ValueError('loss.perceptual > 0 needs loss.perceptual_weights (path to torchvision vgg16 weights)')


def _wmean(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    return (x * w).sum() / w.sum().clamp(min=1e-6)


def dice_loss(logits: torch.Tensor, target: torch.Tensor, present: torch.Tensor) -> torch.Tensor:
    """Soft dice over each frame with a mask (present: per-pixel 0/1, constant per frame)."""
    p = torch.sigmoid(logits) * present
    t = target * present
    inter = (p * t).flatten(1).sum(1)
    denom = (p + t).flatten(1).sum(1)
    frames = present.flatten(1).amax(1)
    dice = 1 - (2 * inter + 1) / (denom + 1)
    return (dice * frames).sum() / frames.sum().clamp(min=1)


def reconstruction_losses(pred: dict[str, torch.Tensor], target: dict[str, torch.Tensor], robot: torch.Tensor,
                          cfg: LossConfig, objects: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Per-term losses; tensors are (N, C, H, W) with N = frames; `robot` is the (N, 1, H, W) robot mask,
    `objects` the (N, 1, H, W) movable-object mask (zeros where a frame has none) or None."""
    w = 1.0 + cfg.robot_weight * robot
    if objects is not None and cfg.object_weight:
        w = w + cfg.object_weight * objects
    terms = {'rgb_l1': _wmean((pred['rgb'] - target['rgb']).abs(), w.expand_as(pred['rgb']))}
    if 'depth' in pred:
        valid = target['depth'][:, 1:2]
        terms['depth_l1'] = _wmean((pred['depth'][:, :1] - target['depth'][:, :1]).abs(), w * valid)
        terms['depth_valid_bce'] = F.binary_cross_entropy_with_logits(pred['depth'][:, 1:2], valid)
    if 'mask' in pred:
        present = target['mask'][:, 1:2]
        bce = F.binary_cross_entropy_with_logits(pred['mask'], target['mask'][:, :1], reduction='none')
        terms['mask_bce'] = _wmean(bce, present)
        terms['mask_dice'] = dice_loss(pred['mask'], target['mask'][:, :1], present)
    return terms


def gate_target_loss(moved_logit: torch.Tensor, warped: torch.Tensor, unmoved: torch.Tensor, target: torch.Tensor,
                     margin: float, keep_exact: bool = False) -> torch.Tensor:
    """The motion gate's own target (all (N, C, H, W), logit (N, 1, H, W)): 1 where the moved reference is
    nearer the real frame than the unmoved one by more than `margin` (mean absolute rgb error over channels), 0
    where it is farther by that much; BCE over the decided pixels (0 when none is). Why: the gate was left to
    learn from the reconstruction alone and barely opened (docs/model.md, "Objects that move"): where the content
    path redraws a pixel anyway, choosing the moved reference changes the loss little.

    keep_exact: pixels where the unmoved reference is within `margin` of the target are decided too, as 0.
    Without it they were free, and the gate opened on still objects and on the unchanged interior of moved ones,
    where the warp resamples (and blurs) what a copy had exactly: moved objects as a whole lost 0.2-0.6 dB."""
    err_w = (warped.detach() - target).abs().mean(1, keepdim=True)
    err_u = (unmoved.detach() - target).abs().mean(1, keepdim=True)
    opens = err_w < err_u - margin
    decided = opens | (err_w > err_u + margin)
    if keep_exact:
        decided = decided | (err_u <= margin)
    if not bool(decided.any()):
        return moved_logit.new_zeros(())
    bce = F.binary_cross_entropy_with_logits(moved_logit, opens.to(moved_logit.dtype), reduction='none')
    return _wmean(bce, decided.to(moved_logit.dtype))


def centroid_shift(future: torch.Tensor, reference: torch.Tensor, min_pixels: float = 3.0
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """The object's motion from its masks (N, 1, H, W) 0/1 in the future frame and in its reference frame:
    (N, 2) centroid shift in pixels (x, y), and (N,) whether it counts (either mask has fewer than `min_pixels`
    pixels, or the area changes by more than 2x: occluded by the arm, out of view)."""
    n, _, h, w = future.shape
    ys = torch.arange(h, device=future.device, dtype=torch.float32) + 0.5
    xs = torch.arange(w, device=future.device, dtype=torch.float32) + 0.5
    grid = torch.stack(torch.meshgrid(xs, ys, indexing='xy'), dim=0)[None]      # (1, 2, H, W): x, y

    def centroid(m: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        m = m.float()
        area = m.flatten(1).sum(1)
        return (grid * m).flatten(2).sum(2) / area.clamp(min=1)[:, None], area

    c_fut, a_fut = centroid(future)
    c_ref, a_ref = centroid(reference)
    ok = (a_fut >= min_pixels) & (a_ref >= min_pixels) & (a_fut <= 2 * a_ref) & (a_ref <= 2 * a_fut)
    return c_fut - c_ref, ok


def object_shift_loss(shift: torch.Tensor, future: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """model.object_motion's shift (N, 2) in grid_sample units against the centroid shift of the object's
    masks (`centroid_shift`), L1 in pixels over the frames that count; 0 when none does."""
    target, ok = centroid_shift(future, reference)
    if not bool(ok.any()):
        return shift.new_zeros(())
    h, w = future.shape[-2:]
    px = shift * shift.new_tensor([w / 2, h / 2])
    return (px[ok] - target[ok].to(px.dtype)).abs().sum(1).mean()


def object_layer_loss(layer_logit: torch.Tensor, reference: torch.Tensor, present: torch.Tensor) -> torch.Tensor:
    """model.object_motion's segmentation of the reference frame: BCE plus soft dice of its logit (N, 1, H, W)
    against the reference's 0/1 object mask (N, 1, H, W), over the frames (N,) whose mask is present; 0 when no
    frame has one. Not class-balanced: every pixel the layer claims is moved with the object, so a false
    positive costs more than a missed edge pixel (balanced BCE gave a layer with IoU 0.07 at 100 steps)."""
    if not bool(present.any()):
        return layer_logit.new_zeros(())
    logit, target = layer_logit[present], reference[present].to(layer_logit.dtype)
    bce = F.binary_cross_entropy_with_logits(logit, target)
    return bce + dice_loss(logit, target, torch.ones_like(target))


class PerceptualLoss(nn.Module):
    """Feature reconstruction loss (Johnson et al.) on VGG16 relu1_2 .. relu4_3, channel-normalized."""

    def __init__(self, weights: str):
        super().__init__()
        from .vgg import VGG16Features

        self.vgg = VGG16Features(weights)

    def forward(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        loss = pred.new_zeros(())
        for a, b in zip(self.vgg(pred), self.vgg(target)):
            loss = loss + F.mse_loss(F.normalize(a, dim=1), F.normalize(b, dim=1))
        return loss


class PatchDiscriminator(nn.Module):
    """A small PatchGAN on RGB (N, 3, H, W) in [-1, 1]: one logit per overlapping patch."""

    def __init__(self, channels: int = 64, layers: int = 3):
        super().__init__()
        mods: list[nn.Module] = [nn.Conv2d(3, channels, 4, 2, 1), nn.LeakyReLU(0.2)]
        ch = channels
        for _ in range(layers - 1):
            mods += [nn.Conv2d(ch, ch * 2, 4, 2, 1), nn.GroupNorm(8, ch * 2), nn.LeakyReLU(0.2)]
            ch *= 2
        mods.append(nn.Conv2d(ch, 1, 3, 1, 1))
        self.net = nn.Sequential(*mods)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


def hinge_d_loss(real: torch.Tensor, fake: torch.Tensor) -> torch.Tensor:
    return 0.5 * (F.relu(1 - real).mean() + F.relu(1 + fake).mean())


def hinge_g_loss(fake: torch.Tensor) -> torch.Tensor:
    return -fake.mean()


def object_flow_loss(flow: torch.Tensor, future: torch.Tensor, reference: torch.Tensor,
                     min_pixels: float = 3.0) -> torch.Tensor:
    """Supervise the motion path where the data says how things moved: in every future frame, the pixels of the
    movable-object mask should take their content from where the mask's centroid was in the reference frame
    (a rigid translation; the photometric loss alone finds only motions of about a pixel on small, flat objects).

    flow (N, 2, H, W) in grid_sample units (2 = the frame side); future / reference (N, 1, H, W) 0/1 object
    masks of the future frame and of its reference frame. Frames that do not count for `centroid_shift`
    (a mask under `min_pixels`, or its area changed by more than 2x) are left out. In pixels."""
    moved, ok = centroid_shift(future, reference, min_pixels)
    if not bool(ok.any()):
        return flow.new_zeros(())
    h, w = flow.shape[-2:]
    scale = flow.new_tensor([w / 2, h / 2])[None, :, None, None]                # grid units -> pixels
    target = -moved.to(flow.dtype)[:, :, None, None] / scale                    # pull from where it was
    fut = future.to(flow.dtype)
    err = ((flow - target) * scale).abs().sum(1, keepdim=True) * fut
    per = err.flatten(1).sum(1) / fut.flatten(1).sum(1).clamp(min=1)
    return per[ok].mean()
