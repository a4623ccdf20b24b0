"""The Robot-Dynamic tokenizer (paper section III-A): RGB + metric depth + robot mask -> discrete tokens.

Two encoder/decoder pairs: the context pair (E_c, D_c) tokenizes frames 1..T0 into a context_grid^2 token
grid each; the dynamics pair (E_p, D_p) tokenizes later frames into a small dynamics_grid^2 grid, both sides
cross-attending to the context features (the `memory`), so future tokens only carry what changed.

`fusion: rd` (the paper): modality-specific patch stems; depth and mask features query the RGB features
(RGB-dominated cross-attention) and modulate them (FiLM); a mask-driven gate weights the fused features
toward the robot / interaction region; one fused token grid per frame. `fusion: naive_concat` (ablation):
every modality is tokenized on its own, giving len(modalities) times the tokens. `modalities: [rgb]` is
the 2D baseline.

`reference: true`: the dynamics decoder draws each future frame as a per-pixel blend of the newest context
frame (the reference, at full resolution) and newly generated content, `out = g * ref + (1 - g) * new`, with
the gate g predicted from the tokens and refined at pixel level beside the reference. Without it a future
frame is rebuilt from 4x4 tokens and an 8x8 feature memory alone, and small objects the tokens cannot carry
vanish (docs/model.md, "Scene fidelity"). Read top to bottom: config, stems, fusion, encoder, decoder,
context memory, tokenizer.
"""
from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import nn

from .layers import Block, CrossAttention, FewOutConv2d, RMSNorm
from .scene_plate import OBJECT_SWAPPED, SWAPPED, context_arm, plate_holes, plate_regions, scene_plate
from .vq import VectorQuantizer

MODALITIES = ('rgb', 'depth', 'mask')
IN_CHANNELS = {'rgb': 3, 'depth': 2, 'mask': 2}     # depth: value + valid flag; mask: mask + mask-present flag
OUT_CHANNELS = {'rgb': 3, 'depth': 2, 'mask': 1}    # depth: value + valid logit; mask: logit
REFERENCE_LOGIT = 6.0   # a reference frame's 0/1 validity or mask bit, as a decoder logit (sigmoid 0.9975)
MOTION_STAY_LOGIT = -4.0   # motion_gate's initial logit: the unmoved reference (see Decoder)
OBJECT_LAYER_LOGIT = -6.0  # object_motion's initial layer logit: no pixel is the object (sigmoid 0.0025)
OBJECT_MOTION_HEADS = ('flow_object_layer', 'flow_object_shift', 'flow_uncover')   # object_motion's modules


@dataclass
class TokenizerConfig:
    resolution: int = 64
    modalities: list[str] = field(default_factory=lambda: ['rgb', 'depth', 'mask'])
    fusion: Literal['rd', 'naive_concat'] = 'rd'
    patch: int = 8                 # context token grid = resolution / patch per side
    dynamics_grid: int = 4         # future-frame token grid per side
    width: int = 128
    heads: int = 4
    stem_depth: int = 1            # modality-specific blocks
    encoder_depth: int = 2
    decoder_depth: int = 2
    mlp_ratio: float = 2.0
    code_dim: int = 32
    context_codebook: int = 1024
    dynamics_codebook: int = 1024
    commit_beta: float = 0.25
    restart_every: int = 200       # dead-code restart period (training steps); 0 disables
    refine_channels: int = 32      # 3x3 conv refinement after un-patchifying; 0 disables
    # Future frames as a gated blend of the newest context frame and new content (module docstring). The
    # dataclass default stays False so that checkpoints saved before it existed load unchanged; the YAML
    # configs turn it on.
    reference: bool = False
    # A motion path for that blend (needs reference): the tokens also decode a displacement field, and the
    # reference is drawn *moved* (backward-warped, `warp_reference`) before the gate, so a pushed object can be
    # carried to where it went instead of either staying put or being redrawn from 16 tokens. Off by default for
    # the same reason as reference; a fine-tune from a checkpoint without it adds it (train-tokenizer --init).
    motion: bool = False
    max_flow: float = 0.25         # largest displacement, as a fraction of the frame side (tanh-bounded)
    # With motion: a per-pixel choice between the moved and the unmoved reference, so what stands still is
    # copied exactly (a bilinear warp by a flow that is small but not zero blurs it). Off by default so that
    # motion checkpoints saved before it existed load unchanged.
    motion_gate: bool = False
    # With motion: a per-object displacement. A small convolutional net segments the reference frame into the
    # movable object (one layer, trained on the store's object_mask by loss.object_layer) and the rest; the tokens
    # give that layer one translation per future frame (pooled over the tokens that cover it); the layer's pixels,
    # moved by it, take the reference translated rigidly, in front of the dense field, and are drawn from the moved
    # reference. Why: the dense field, one vector per 8x8 patch shared with the arm beside it, was wrong often
    # enough on small objects that copying them did better (docs/model.md "Objects that move"). Off by default so
    # that checkpoints saved before it existed load unchanged; a fine-tune adds it (train-tokenizer --init).
    object_motion: bool = False
    # object_motion's shifts shorter than this many pixels (on either axis) count as none: the object is copied
    # where it was. Its read-out is least sure under a pixel, and a still object copied exactly is worth more than
    # one moved a little by mistake (docs/model.md "A warp per object"). 0 keeps every shift.
    object_min_shift: float = 0.0
    # With object_motion: the object's shift is coded, not read out. The dynamics encoder sees the future frame, so
    # it finds the shift by matching the reference's object layer against that frame (block matching, as a video
    # codec's encoder finds its motion vectors), and codes it as two more tokens per future frame (x, then y), each
    # one of the signed magnitudes below or zero. The world model predicts them like any other token; the decoder
    # moves the layer by the code. Why: read out of the decoder's trunk the shift was 2.7-4.8 px off, and a wrong
    # shift of a still object cost more than the right ones gained; with the exact shift the same decoder drew
    # moved objects +2.7 / +3.8 dB better (docs/model.md "A warp per object"). Off by default so that checkpoints
    # saved before it existed load unchanged.
    object_code: bool = False
    # the non-zero magnitudes (pixels, increasing) a coded shift may take on each axis: finer where most moves are
    object_code_bins: list[float] = field(default_factory=lambda: [0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0,
                                                                   7.0, 8.0, 10.0, 12.0, 16.0])
    # a shift is coded only where its matching error is at most (1 - margin) times the unmoved object's: a still
    # object copied exactly is worth more than one moved a little by mistake
    object_code_margin: float = 0.2
    # With reference and a mask modality: where the reference frame shows the arm and the frame being drawn does
    # not (its own decoded mask), the blend's reference is the scene behind the arm (`scene_plate`) instead, so a
    # gate that copies the reference there draws the table, not a ghost of the arm. With object_motion the moved
    # object stays in front of that scene, drawn without the arm that covered it (`scene_plate.plate_regions`).
    # Decode-time only (no weights): `rodyn export --scene-plate` turns it on for a trained model (docs/model.md
    # "The place the arm left", "An object and the plate").
    scene_plate: bool = False
    depth_mean: float = 1.0        # metres; set from the dataset statistics when training starts
    depth_std: float = 0.5

    def __post_init__(self) -> None:
        from . import limits as L  # bounds documented there; checked first so nothing below can divide by 0
        if not isinstance(self.modalities, (list, tuple)):
            raise ValueError(f'modalities must be a list, got {self.modalities!r}')
        if self.fusion not in ('rd', 'naive_concat'):
            raise ValueError(f"fusion must be 'rd' or 'naive_concat', got {self.fusion!r}")
        L.check_int('resolution', self.resolution, 1, L.MAX_RESOLUTION)
        L.check_int('patch', self.patch, 1, self.resolution)
        L.check_int('dynamics_grid', self.dynamics_grid, 1, L.MAX_RESOLUTION)
        L.check_int('width', self.width, 1, L.MAX_WIDTH)
        L.check_int('heads', self.heads, 1, min(L.MAX_HEADS, self.width))
        for name in ('stem_depth', 'encoder_depth', 'decoder_depth'):
            L.check_int(name, getattr(self, name), 0, L.MAX_LAYERS)
        L.check_float('mlp_ratio', self.mlp_ratio, 0.0, L.MAX_MLP_RATIO, lo_open=True)
        if int(self.width * self.mlp_ratio) < 1:
            raise ValueError(f'width {self.width} * mlp_ratio {self.mlp_ratio} gives an empty MLP')
        L.check_int('code_dim', self.code_dim, 1, L.MAX_CODE_DIM)
        L.check_int('context_codebook', self.context_codebook, 1, L.MAX_CODEBOOK)
        L.check_int('dynamics_codebook', self.dynamics_codebook, 1, L.MAX_CODEBOOK)
        L.check_float('commit_beta', self.commit_beta, 0.0, L.MAX_ABS_VALUE)
        L.check_int('restart_every', self.restart_every, 0, 10 ** 9)
        L.check_int('refine_channels', self.refine_channels, 0, L.MAX_CHANNELS)
        L.check_float('max_flow', self.max_flow, 0.0, 2.0, lo_open=True)
        L.check_float('object_min_shift', self.object_min_shift, 0.0, float(self.resolution))
        if self.motion and not self.reference:
            raise ValueError('motion: true moves the reference frame and needs reference: true')
        if self.scene_plate and not (self.reference and 'mask' in self.modalities):
            raise ValueError('scene_plate: true swaps the arm out of the blend\'s reference and needs reference: true '
                             'and the mask modality')
        if self.object_motion and not self.motion:
            raise ValueError('object_motion: true moves an object layer of the reference and needs motion: true')
        if self.object_code and not self.object_motion:
            raise ValueError("object_code: true codes the shift of object_motion's layer; needs object_motion: true")
        bins = self.object_code_bins
        if not isinstance(bins, (list, tuple)) or not bins or len(bins) > L.MAX_CODEBOOK // 4:
            raise ValueError(f'object_code_bins must be a non-empty list of at most {L.MAX_CODEBOOK // 4} '
                             f'magnitudes, got {bins!r}')
        L.check_floats('object_code_bins', bins, 0.0, float(self.resolution))
        if any(b <= 0 for b in bins) or any(b2 <= b1 for b1, b2 in zip(bins, bins[1:])):
            raise ValueError(f'object_code_bins must be positive and increasing, got {list(bins)}')
        if self.object_code and bins[-1] > self.max_flow * self.resolution:
            raise ValueError(f'object_code_bins reach {bins[-1]} px, past max_flow ({self.max_flow} of '
                             f'{self.resolution} px = {self.max_flow * self.resolution:g} px)')
        L.check_float('object_code_margin', self.object_code_margin, 0.0, 0.99)
        if self.motion_gate and not self.motion:
            raise ValueError('motion_gate: true chooses between the moved and the unmoved reference and needs '
                             'motion: true')
        L.check_float('depth_mean', self.depth_mean, -L.MAX_ABS_VALUE, L.MAX_ABS_VALUE)
        L.check_float('depth_std', self.depth_std, 0.0, L.MAX_ABS_VALUE, lo_open=True)
        bad = [m for m in self.modalities if m not in MODALITIES]
        if bad or not self.modalities or 'rgb' not in self.modalities or len(set(self.modalities)) != len(
                self.modalities):
            raise ValueError(f'modalities must include rgb and be a subset of {MODALITIES}, got {self.modalities}')
        if self.resolution % self.patch:
            raise ValueError(f'resolution {self.resolution} is not divisible by patch {self.patch}')
        if self.context_grid % self.dynamics_grid:
            raise ValueError(f'context grid {self.context_grid} is not a multiple of dynamics_grid '
                             f'{self.dynamics_grid}')
        if self.width % self.heads:
            raise ValueError(f'width {self.width} is not divisible by heads {self.heads}')
        if self.context_grid ** 2 * len(self.modalities) > L.MAX_TOKENS:
            raise ValueError(f'context grid {self.context_grid}x{self.context_grid} gives more than '
                             f'{L.MAX_TOKENS} tokens per frame')

    @property
    def context_grid(self) -> int:
        return self.resolution // self.patch

    @property
    def fused(self) -> bool:
        """One fused grid per frame (rd with depth or mask); otherwise one grid per modality."""
        return self.fusion == 'rd' and len(self.modalities) > 1

    @property
    def streams(self) -> int:
        return 1 if self.fused else len(self.modalities)

    @property
    def context_tokens(self) -> int:
        return self.streams * self.context_grid ** 2

    @property
    def code_tokens(self) -> int:
        """object_code's tokens per future frame (x, y), after the quantized ones."""
        return 2 if self.object_code else 0

    @property
    def code_vocab(self) -> int:
        """The values one code token takes: each magnitude with either sign, and zero."""
        return 2 * len(self.object_code_bins) + 1 if self.object_code else 0

    @property
    def shift_values(self) -> list[float]:
        """Pixels per code index, increasing: -bins[-1] .. 0 .. bins[-1]."""
        b = [float(v) for v in self.object_code_bins]
        return [-v for v in reversed(b)] + [0.0] + b

    @property
    def quantized_tokens(self) -> int:
        """The vector-quantized tokens per future frame."""
        return self.streams * self.dynamics_grid ** 2

    @property
    def dynamics_tokens(self) -> int:
        return self.quantized_tokens + self.code_tokens

    @property
    def dynamics_vocab(self) -> int:
        """Ids of a future frame's tokens: the codebook's, then object_code's (dynamics_codebook + index)."""
        return self.dynamics_codebook + self.code_vocab


class PatchStem(nn.Module):
    """Patchify (conv k=s=patch) + learned 2-D positions + modality-specific blocks."""

    def __init__(self, cfg: TokenizerConfig, in_ch: int):
        super().__init__()
        self.proj = nn.Conv2d(in_ch, cfg.width, cfg.patch, stride=cfg.patch)
        self.pos = nn.Parameter(torch.zeros(1, cfg.context_grid ** 2, cfg.width))
        nn.init.trunc_normal_(self.pos, std=0.02)
        self.blocks = nn.ModuleList(Block(cfg.width, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.stem_depth))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.proj(x).flatten(2).transpose(1, 2) + self.pos
        for blk in self.blocks:
            x = blk(x)
        return x


class RDFusion(nn.Module):
    """RGB-dominated cross-attention and mask-driven fusion into one grid.

    depth / mask tokens query the RGB tokens; together they modulate RGB (scale and shift); a gate computed
    from the mask features scales the fused tokens up where the robot / interaction is (g in (0, 1),
    fused * (1 + g)), so the quantizer spends its capacity there.
    """

    def __init__(self, cfg: TokenizerConfig):
        super().__init__()
        c = cfg.width
        self.aux = [m for m in cfg.modalities if m != 'rgb']
        self.query = nn.ModuleDict({m: CrossAttention(c, cfg.heads) for m in self.aux})
        self.film = nn.Linear(c * len(self.aux), 2 * c)
        self.mix = nn.Linear(c * len(self.aux), c)
        nn.init.zeros_(self.film.weight)
        nn.init.zeros_(self.film.bias)
        self.has_mask = 'mask' in self.aux
        if self.has_mask:
            self.gate = nn.Sequential(RMSNorm(c), nn.Linear(c, 1))
        self.norm = RMSNorm(c)

    def forward(self, feats: dict[str, torch.Tensor]) -> torch.Tensor:
        rgb = feats['rgb']
        aux = torch.cat([self.query[m](feats[m], rgb) for m in self.aux], dim=-1)
        scale, shift = self.film(aux).chunk(2, dim=-1)
        fused = rgb * (1 + scale) + shift + self.mix(aux)
        if self.has_mask:
            fused = fused * (1 + torch.sigmoid(self.gate(feats['mask'])))
        return self.norm(fused)


def merge(x: torch.Tensor, grid: int, f: int) -> torch.Tensor:
    """(B, grid^2, C) -> (B, (grid/f)^2, f*f*C): f x f neighbouring tokens become one."""
    b, _, c = x.shape
    g = grid // f
    x = x.view(b, g, f, g, f, c).permute(0, 1, 3, 2, 4, 5)
    return x.reshape(b, g * g, f * f * c)


def unmerge(x: torch.Tensor, grid: int, f: int) -> torch.Tensor:
    """Inverse of `merge`: (B, (grid/f)^2, f*f*C) -> (B, grid^2, C)."""
    b, _, fc = x.shape
    g, c = grid // f, fc // (f * f)
    x = x.view(b, g, g, f, f, c).permute(0, 1, 3, 2, 4, 5)
    return x.reshape(b, grid * grid, c)


class Encoder(nn.Module):
    """Stems -> (fusion) -> trunk -> (merge to the dynamics grid) -> pre-quantization projection."""

    def __init__(self, cfg: TokenizerConfig, dynamics: bool):
        super().__init__()
        self.cfg, self.dynamics = cfg, dynamics
        self.stems = nn.ModuleDict({m: PatchStem(cfg, IN_CHANNELS[m]) for m in cfg.modalities})
        self.fusion = RDFusion(cfg) if cfg.fused else None
        if not cfg.fused:
            self.stream_embed = nn.Parameter(torch.zeros(cfg.streams, 1, cfg.width))
        self.blocks = nn.ModuleList(Block(cfg.width, cfg.heads, cfg.mlp_ratio, cross=dynamics)
                                    for _ in range(cfg.encoder_depth))
        self.f = cfg.context_grid // cfg.dynamics_grid
        in_dim = cfg.width * (self.f ** 2 if dynamics else 1)
        self.pre_quant = nn.Sequential(RMSNorm(in_dim), nn.Linear(in_dim, cfg.code_dim))

    def features(self, inputs: dict[str, torch.Tensor]) -> torch.Tensor:
        """(B', N, C) token features: B' = B for a fused grid, B * streams otherwise."""
        feats = {m: self.stems[m](inputs[m]) for m in self.cfg.modalities}
        if self.fusion is not None:
            return self.fusion(feats)
        x = torch.stack([feats[m] for m in self.cfg.modalities], dim=1) + self.stream_embed.unsqueeze(0)
        return x.flatten(0, 1)

    def forward(self, inputs: dict[str, torch.Tensor], memory: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """(z_e (B', n_tokens, code_dim), trunk features (B', N, C))."""
        x = self.features(inputs)
        for blk in self.blocks:
            x = blk(x, memory)
        feats = x
        if self.dynamics:
            x = merge(x, self.cfg.context_grid, self.f)
        return self.pre_quant(x), feats


class Decoder(nn.Module):
    """Post-quantization projection -> (unmerge) -> trunk -> per-modality pixel heads."""

    def __init__(self, cfg: TokenizerConfig, dynamics: bool):
        super().__init__()
        self.cfg, self.dynamics = cfg, dynamics
        self.f = cfg.context_grid // cfg.dynamics_grid
        out_dim = cfg.width * (self.f ** 2 if dynamics else 1)
        self.post_quant = nn.Linear(cfg.code_dim, out_dim)
        self.pos = nn.Parameter(torch.zeros(1, cfg.context_grid ** 2, cfg.width))
        nn.init.trunc_normal_(self.pos, std=0.02)
        if not cfg.fused:
            self.stream_embed = nn.Parameter(torch.zeros(cfg.streams, 1, cfg.width))
        self.blocks = nn.ModuleList(Block(cfg.width, cfg.heads, cfg.mlp_ratio, cross=dynamics)
                                    for _ in range(cfg.decoder_depth))
        self.norm = RMSNorm(cfg.width)
        p2 = cfg.patch ** 2
        self.heads = nn.ModuleDict({m: nn.Linear(cfg.width, OUT_CHANNELS[m] * p2) for m in cfg.modalities})
        r = cfg.refine_channels
        self.refine = nn.ModuleDict({m: nn.Sequential(
            nn.Conv2d(OUT_CHANNELS[m], r, 3, padding=1), nn.SiLU(), FewOutConv2d(r, OUT_CHANNELS[m], 3, padding=1))
            for m in cfg.modalities}) if r else None
        self.blend = dynamics and cfg.reference
        if self.blend:   # per-modality gate: a coarse logit per pixel from the tokens, refined beside the reference
            self.gate_heads = nn.ModuleDict({m: nn.Linear(cfg.width, p2) for m in cfg.modalities})
            g = max(r, 16)
            self.gate_refine = nn.ModuleDict({m: nn.Sequential(
                nn.Conv2d(1 + 2 * OUT_CHANNELS[m], g, 3, padding=1), nn.SiLU(), FewOutConv2d(g, 1, 3, padding=1))
                for m in cfg.modalities})
            for m in cfg.modalities:   # start by copying where nothing says otherwise
                nn.init.zeros_(self.gate_heads[m].weight)
                nn.init.constant_(self.gate_heads[m].bias, 2.0)
                nn.init.zeros_(self.gate_refine[m][-1].weight)
                nn.init.zeros_(self.gate_refine[m][-1].bias)
        self.motion = self.blend and cfg.motion
        if self.motion:
            # One displacement field for the scene (rgb, depth and mask move together): a coarse vector per token
            # (bilinearly upsampled; its gradient pools a whole patch, so it can find motions of several pixels)
            # plus a per-pixel correction (edges). Zero at the start: the warp is the identity, and a fine-tune
            # from a checkpoint without motion begins exactly where that checkpoint was.
            self.flow_coarse = nn.Linear(cfg.width, 2)
            self.flow_fine = nn.Linear(cfg.width, 2 * p2)
            for head in (self.flow_coarse, self.flow_fine):
                nn.init.zeros_(head.weight)
                nn.init.zeros_(head.bias)
            # motion_gate: one logit per pixel, moved (1) vs unmoved (0) reference, shared by the modalities.
            # It starts at 'stay' (sigmoid(-4) = 0.018), i.e. as the plain blend, and takes moved content only
            # where that lowers the loss: without the gate, the warp by a small but non-zero flow blurred still
            # objects (object-still PSNR 26 dB after 100 steps, the blend's 92; docs/model.md "Objects that
            # move"). loss.warp trains the flow on the warped frame itself, so it learns while the gate stays.
            self.flow_stay = nn.Linear(cfg.width, p2) if cfg.motion_gate else None
            if self.flow_stay is not None:
                nn.init.zeros_(self.flow_stay.weight)
                nn.init.constant_(self.flow_stay.bias, MOTION_STAY_LOGIT)
        self.object_motion = self.motion and cfg.object_motion
        if self.object_motion:
            # object_motion (TokenizerConfig): the layer from the reference alone (it is known before any future
            # token), at full resolution so that its edge is the object's; its translation from the trunk (dx, dy
            # and a pooling logit per token); and a term of every gate from (layer in the reference, layer moved):
            # what the object uncovers is not in the reference and must go to the new content. All start at
            # 'no object', zero shift and no gate change: the fine-tune begins at the checkpoint's outputs.
            ref_ch = sum(OUT_CHANNELS[m] for m in cfg.modalities)
            # (dilated: a 17-pixel view, enough to tell a small object from the gripper beside it)
            self.flow_object_layer = nn.Sequential(
                nn.Conv2d(ref_ch, 16, 3, padding=1), nn.SiLU(), nn.Conv2d(16, 16, 3, padding=2, dilation=2),
                nn.SiLU(), nn.Conv2d(16, 16, 3, padding=4, dilation=4), nn.SiLU(), FewOutConv2d(16, 1, 3, padding=1))
            nn.init.zeros_(self.flow_object_layer[-1].weight)
            nn.init.constant_(self.flow_object_layer[-1].bias, OBJECT_LAYER_LOGIT)
            self.flow_object_shift = nn.Sequential(nn.Linear(cfg.width, cfg.width), nn.SiLU(), nn.Linear(cfg.width, 3))
            self.flow_uncover = nn.Conv2d(2, 1, 3, padding=1)
            for head in (self.flow_object_shift[-1], self.flow_uncover):
                nn.init.zeros_(head.weight)
                nn.init.zeros_(head.bias)

    def _unpatchify(self, x: torch.Tensor, ch: int) -> torch.Tensor:
        b, g, p = x.shape[0], self.cfg.context_grid, self.cfg.patch
        x = x.view(b, g, g, ch, p, p).permute(0, 3, 1, 4, 2, 5)
        return x.reshape(b, ch, g * p, g * p)

    def flow(self, x: torch.Tensor) -> torch.Tensor:
        """Trunk features (B, N, C) -> displacement (B, 2, H, W) in grid_sample units (x, y; 2 = the frame
        side), bounded by cfg.max_flow: where each output pixel takes its reference content from."""
        g = self.cfg.context_grid
        coarse = self.flow_coarse(x).transpose(1, 2).reshape(x.shape[0], 2, g, g)
        size = g * self.cfg.patch
        coarse = nn.functional.interpolate(coarse, size=(size, size), mode='bilinear', align_corners=False)
        raw = coarse + self._unpatchify(self.flow_fine(x), 2)
        return 2.0 * self.cfg.max_flow * torch.tanh(raw)

    def object_shift(self, x: torch.Tensor, layer: torch.Tensor) -> torch.Tensor:
        """Trunk features (B, N, C) and the reference's object layer (B, 1, H, W) in [0, 1] -> the object's
        motion (B, 2) in grid_sample units (x, y; its content moves by +shift), bounded by cfg.max_flow. Each token
        proposes a shift; they are pooled by a learned logit plus the log of the layer's share of the token's
        patch, so the tokens that cover the object in the reference speak for it."""
        # a read-out of the trunk (detached): its pixel-sized targets would otherwise outweigh the frame's terms in
        # the trunk's gradient (norm 120-170 against 8-12), and depth and mask fell behind the same fine-tune without
        o = self.flow_object_shift(x.detach())                                      # (B, N, 3)
        share = nn.functional.avg_pool2d(layer, self.cfg.patch).flatten(1)          # (B, N)
        w = torch.softmax(o[..., 2] + torch.log(share + 1e-4), dim=1)
        shift = 2.0 * self.cfg.max_flow * torch.tanh((w[..., None] * o[..., :2]).sum(1))
        if self.cfg.object_min_shift > 0:   # grid units -> pixels: 2 grid units are the frame side
            px = shift.abs() * shift.new_tensor([self.cfg.resolution / 2, self.cfg.resolution / 2])
            shift = torch.where(px.amax(1, keepdim=True) < self.cfg.object_min_shift, torch.zeros_like(shift), shift)
        return shift

    def object_layer_logit(self, reference: dict[str, torch.Tensor]) -> torch.Tensor:
        """model.object_motion's object layer of a reference frame (per modality (B, OUT_CHANNELS, H, W) in
        decoder-output space): a logit (B, 1, H, W)."""
        dtype = self.flow_object_layer[0].weight.dtype
        return self.flow_object_layer(torch.cat([reference[m].to(dtype) for m in self.cfg.modalities], dim=1))

    def forward(self, z_q: torch.Tensor, memory: torch.Tensor | None = None,
                reference: dict[str, torch.Tensor] | None = None, return_content: bool = False,
                outputs: Collection[str] | None = None, object_layer_logit: torch.Tensor | None = None,
                object_shift: torch.Tensor | None = None, scene: dict[str, torch.Tensor] | None = None,
                scene_arm: torch.Tensor | None = None, known_arm: torch.Tensor | None = None):
        """reference: per modality (B, OUT_CHANNELS, H, W) in decoder-output space (see `reference_outputs`),
        required when this decoder blends (a dynamics decoder with cfg.reference). With return_content, also
        the new content before the blend (for the training loss that keeps that path learning) and, with
        cfg.motion, the moved reference ('warped', per modality) and the displacement field ('flow').
        outputs: only these modalities' pixel heads run (a scores-only rollout needs the mask alone); the
        trunk, and so every output it gives, is the same as with all of them. object_layer_logit: the
        reference's object layer when the caller has it (`object_layer_logit`; computed here otherwise).
        object_shift: the object's coded motion (B, 2) in grid_sample units, required with cfg.object_code (and
        then used instead of the trunk's read-out). scene, scene_arm: the scene behind the arm and the reference's
        arm (`ContextMemory.scene`): the reference's arm pixels that this frame's decoded mask calls free are
        blended from the scene instead (cfg.scene_plate): colour only (`scene_plate.SWAPPED`), or every modality
        where the frame's arm is known (known_arm (B, 1, H, W) in [0, 1], a mask rendered from the arm's model,
        used instead of the decoded one)."""
        cfg = self.cfg
        if self.blend and reference is None:
            raise ValueError('this dynamics decoder blends with the newest context frame and needs its reference')
        if self.object_motion and cfg.object_code and object_shift is None:
            raise ValueError('this dynamics decoder moves the object by its coded shift (object_code) and needs it')
        x = self.post_quant(z_q)
        if self.dynamics:
            x = unmerge(x, cfg.context_grid, self.f)
        x = x + self.pos
        if not cfg.fused:
            b = x.shape[0] // cfg.streams
            x = (x.view(b, cfg.streams, *x.shape[1:]) + self.stream_embed.unsqueeze(0)).flatten(0, 1)
        for blk in self.blocks:
            x = blk(x, memory)
        x = self.norm(x)
        if not cfg.fused:   # stream i decodes only its own modality
            x = x.view(-1, cfg.streams, *x.shape[1:])
            chunks = {m: x[:, i] for i, m in enumerate(cfg.modalities)}
        else:
            chunks = {m: x for m in cfg.modalities}
        heads = [m for m in chunks if outputs is None or m in outputs]
        full_reference = reference
        swap = scene is not None and self.blend
        if swap:   # the mask first: its decoded frame says where the arm is no longer
            heads = ['mask'] + [m for m in heads if m != 'mask']
        if reference is not None and outputs is not None:
            reference = {m: reference[m] for m in heads}   # only those are blended (and moved)
        out, content = {}, {}
        uncover = moved_layer = unarmed = None
        unarmed_by = {}
        if self.motion:   # fused: one grid; per modality otherwise, the rgb stream's motion moves every modality
            flow = self.flow(chunks['rgb'])
            if self.object_motion:   # the object layer, moved rigidly, in front of the dense field
                layer_logit = (object_layer_logit if object_layer_logit is not None
                               else self.object_layer_logit(full_reference))
                # Layer and shift learn from their own targets only (loss.object_layer, loss.object_shift), not
                # through the frame: from the reconstruction, a layer that claimed the wrong pixels learnt to
                # shove itself out of view (the shift ran to max_flow), not to find the object.
                layer = torch.sigmoid(layer_logit).to(flow.dtype).detach()
                shift = (object_shift.to(flow.dtype) if object_shift is not None
                         else self.object_shift(chunks['rgb'], layer))
                pull = (-shift.detach())[:, :, None, None].expand_as(flow)         # take it from where it was
                moved_layer = move_layer(layer, pull)
                flow = (1 - moved_layer) * flow + moved_layer * pull
                uncover = self.flow_uncover(torch.cat([layer, moved_layer], dim=1))
                content['object_layer_logit'], content['object_shift'] = layer_logit, shift
            warped = warp_reference(reference, flow)
            if swap and moved_layer is not None:
                # the moved object taken from the reference with its arm taken out (the plate where the reference
                # shows the arm), so an arm that covered it does not travel with it; used off this frame's arm
                freed = arm_free(reference, scene, scene_arm, known_arm is not None)   # only what it changes
                unarmed = {m: v - warped[m] for m, v in warp_reference(freed, flow).items()}
            content['warped'], content['flow'] = warped, flow
            if self.flow_stay is not None:
                moved_logit = self._unpatchify(self.flow_stay(chunks['rgb']), 1)
                moved = torch.sigmoid(moved_logit)
                if self.object_motion:   # the moved object layer is drawn from the moved reference
                    moved = 1 - (1 - moved) * (1 - moved_layer)
                # for loss.gate_target: the gate's logit and the unmoved rgb it chooses against
                if 'rgb' in reference:   # (a mask-only decode blends the mask alone)
                    content['moved_logit'], content['unmoved_rgb'] = moved_logit, reference['rgb']
                reference = {m: moved * warped[m] + (1 - moved) * reference[m].to(warped[m].dtype)
                             for m in reference}
            else:
                moved, reference = 1.0, warped
        left = {}   # per modality: where the plate stands in for the reference (scene_plate)
        for m in heads:
            ref = reference[m] if self.blend else None
            if m in unarmed_by:   # the moved object, arm-free where this frame's arm is not
                ref = ref + unarmed_by[m].to(ref.dtype) * unarmed[m].to(ref.dtype)
            if left.get(m) is not None and m in scene:   # where the arm or the object left: the scene behind it
                ref = toward(ref, scene[m], left[m])
            img, body = self._head(m, chunks[m], ref, uncover)
            content[m] = body
            if swap and m == 'mask':
                arm = known_arm.float() if known_arm is not None else torch.sigmoid(img.float())
                left = plate_regions(scene_arm, arm, known_arm is not None,
                                     None if moved_layer is None else layer, moved_layer)
                if unarmed is not None:
                    unarmed_by = {m: moved * moved_layer * (1 - arm) for m in unarmed}
                if outputs is not None and 'mask' not in outputs:
                    continue
            out[m] = img
        return (out, content) if return_content else out

    def _head(self, m: str, xm: torch.Tensor, ref: torch.Tensor | None, uncover: torch.Tensor | None
              ) -> tuple[torch.Tensor, torch.Tensor]:
        """One modality's frame from its trunk features: (the output, the new content before the blend)."""
        img = self._unpatchify(self.heads[m](xm), OUT_CHANNELS[m])
        img = img + self.refine[m](img) if self.refine is not None else img
        if not self.blend:
            return img, img
        ref = ref.to(img.dtype)
        logit = self._unpatchify(self.gate_heads[m](xm), 1)
        logit = logit + self.gate_refine[m](torch.cat([logit, img, ref], dim=1))
        if uncover is not None:
            logit = logit + uncover.to(logit.dtype)
        g = torch.sigmoid(logit)
        return g * ref + (1 - g) * img, img


def reference_outputs(inputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """One frame's normalized model inputs (per modality (B, IN_CHANNELS, H, W)) as decoder outputs would
    express them: rgb as is; depth value + validity logit; mask logit (0 where the mask is absent)."""
    out = {'rgb': inputs['rgb']}
    if 'depth' in inputs:
        d = inputs['depth']
        out['depth'] = torch.stack([d[:, 0], (2 * d[:, 1] - 1) * REFERENCE_LOGIT], dim=1)
    if 'mask' in inputs:
        m = inputs['mask']
        out['mask'] = ((2 * m[:, 0] - 1) * REFERENCE_LOGIT * m[:, 1])[:, None]
    return out


def warp_reference(reference: dict[str, torch.Tensor], flow: torch.Tensor) -> dict[str, torch.Tensor]:
    """Backward warp: output pixel p takes the reference at p + flow(p) (bilinear; border pixels repeat past
    the edge). Every modality moves by the same field, so depth and mask stay registered with the colour.

    Occlusion: each output pixel pulls from exactly one place, so two sources never collide in one pixel (the
    problem forward splatting solves with depth order). What a backward warp cannot draw is content that was
    hidden in the reference (the table behind a pushed object): the gate hands those pixels to the new content.
    Depth and mask logits are resampled as values; at an object's edge a bilinear mix of near and far depth
    lies between the two, which the gate and the loss on depth correct where it matters."""
    grid = sampling_grid(flow)
    return {m: nn.functional.grid_sample(v.to(flow.dtype), grid, mode='bilinear', padding_mode='border',
                                         align_corners=False) for m, v in reference.items()}


def arm_free(reference: dict[str, torch.Tensor], scene: dict[str, torch.Tensor], scene_arm: torch.Tensor,
             arm_known: bool) -> dict[str, torch.Tensor]:
    """The modalities of the reference (per modality (B, C, H, W)) whose arm (scene_arm (B, 1, H, W) in [0, 1])
    the scene plate replaces: colour (`scene_plate.SWAPPED`), every modality the plate has where the arm is known.
    The others are left out (nothing changes there)."""
    return {m: toward(v, scene[m], scene_arm) for m, v in reference.items()
            if m in scene and (m in SWAPPED or arm_known)}


def toward(ref: torch.Tensor, target: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """ref moved toward target by weight (broadcast; 0: ref, 1: target), in ref's dtype."""
    return ref + weight.to(ref.dtype) * (target.to(ref.dtype) - ref)


def sampling_grid(flow: torch.Tensor) -> torch.Tensor:
    """A backward warp's grid_sample grid (B, H, W, 2): each pixel centre (x, y in [-1, 1]) plus flow (B, 2, H, W)."""
    h, w = flow.shape[-2:]
    ys = (torch.arange(h, device=flow.device, dtype=flow.dtype) + 0.5) / h * 2 - 1
    xs = (torch.arange(w, device=flow.device, dtype=flow.dtype) + 0.5) / w * 2 - 1
    base = torch.stack(torch.meshgrid(xs, ys, indexing='xy'), dim=-1)          # (H, W, 2): x, y
    return base[None] + flow.permute(0, 2, 3, 1)


def move_layer(layer: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
    """A (B, 1, H, W) layer backward-warped like the reference, but zero past the edge: a layer moved off the
    frame leaves nothing behind, where border padding would smear its edge pixels inwards."""
    return nn.functional.grid_sample(layer.to(flow.dtype), sampling_grid(flow), mode='bilinear',
                                     padding_mode='zeros', align_corners=False)


def match_object_shift(reference: dict[str, torch.Tensor], future: dict[str, torch.Tensor], layer: torch.Tensor,
                       max_px: float, margin: float, min_area: float = 4.0) -> torch.Tensor:
    """The object's displacement in pixels (B, 2: x, y; its content moves by +shift) from the reference frame to a
    future frame, both per modality (B, OUT_CHANNELS, H, W) in decoder-output space, and the reference's object
    layer (B, 1, H, W) in [0, 1]: object_code's block matching.

    Every integer shift s with |s| <= max_px on both axes scores the mean squared difference (rgb, and depth where
    valid) between the layer's pixels q in the reference and the future frame at q + s, leaving out pixels where the
    future frame shows the robot (it passes over the object) or lies past the edge. The sums for all shifts at once
    are cross-correlations, computed with FFTs. The best shift is refined to sub-pixel by a parabola through its
    neighbours on each axis. It is kept only where its error is at most (1 - margin) times the zero shift's and more
    than a third of the layer stays in view; a layer under min_area pixels is no object. Otherwise the shift is 0."""
    fft = torch.fft
    x = layer[:, 0].float()
    b, h, w = x.shape
    r = int(max_px)
    lw = (x > 0.5).float() * x                               # the layer's sure pixels, weighted by certainty
    fw = torch.ones_like(x)                                  # where the future frame may be compared
    if 'mask' in future:
        fw = fw * (future['mask'][:, 0].float() < 0)         # not the robot (a logit: > 0 is the robot)
    rc, fc = [reference['rgb'].float()], [future['rgb'].float()]
    if 'depth' in reference and 'depth' in future:
        lw = lw * (reference['depth'][:, 1].float() > 0)
        fw = fw * (future['depth'][:, 1].float() > 0)
        rc.append(reference['depth'][:, :1].float())
        fc.append(future['depth'][:, :1].float())
    ref, fut = torch.cat(rc, 1), torch.cat(fc, 1)            # (B, C, H, W)
    size = (h + r, w + r)                                    # zero padding: no shift up to r wraps around

    def spec(v: torch.Tensor) -> torch.Tensor:
        return fft.rfft2(v, s=size)

    def corr(a_hat: torch.Tensor, b_hat: torch.Tensor) -> torch.Tensor:
        """sum_q B(q) A(q + s) for every s, s mod size."""
        return fft.irfft2(a_hat * b_hat.conj(), s=size)

    fw_hat = spec(fw)
    num = corr(fw_hat, spec(lw * (ref ** 2).sum(1)))
    num = num + corr(spec(fw * (fut ** 2).sum(1)), spec(lw))
    num = num - 2 * corr(spec(fw[:, None] * fut), spec(lw[:, None] * ref)).sum(1)
    den = corr(fw_hat, spec(lw))
    idx_y = torch.arange(-r, r + 1, device=x.device) % size[0]
    idx_x = torch.arange(-r, r + 1, device=x.device) % size[1]
    num, den = num[:, idx_y][:, :, idx_x], den[:, idx_y][:, :, idx_x]      # (B, 2r + 1, 2r + 1): [dy, dx]
    area = lw.sum((1, 2))
    err = torch.where(den > area[:, None, None] / 3, num.clamp(min=0) / den.clamp(min=1e-6),
                      torch.full_like(num, float('inf')))
    flat = err.flatten(1)
    best = flat.argmin(1)
    by, bx = best // (2 * r + 1), best % (2 * r + 1)
    rows = torch.arange(b, device=x.device)

    def refine(center: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
        curv = lo - 2 * center + hi
        ok = torch.isfinite(lo) & torch.isfinite(hi) & (curv > 1e-9)
        return torch.where(ok, (0.5 * (lo - hi) / curv.clamp(min=1e-9)).clamp(-0.5, 0.5), torch.zeros_like(center))

    e0 = err[rows, by, bx]
    get = lambda yy, xx: err[rows, yy.clamp(0, 2 * r), xx.clamp(0, 2 * r)].masked_fill(   # noqa: E731
        (yy < 0) | (yy > 2 * r) | (xx < 0) | (xx > 2 * r), float('inf'))
    fx = refine(e0, get(by, bx - 1), get(by, bx + 1))
    fy = refine(e0, get(by - 1, bx), get(by + 1, bx))
    shift = torch.stack([bx - r + fx, by - r + fy], 1)
    zero = err[:, r, r]
    keep = torch.isfinite(e0) & (area >= min_area) & (e0 <= (1 - margin) * zero)
    return torch.where(keep[:, None], shift, torch.zeros_like(shift))


def quantize_shift(shift_px: torch.Tensor, values: list[float]) -> torch.Tensor:
    """Pixels (..., 2) -> object_code indices (..., 2): the nearest of `values` (TokenizerConfig.shift_values)."""
    v = shift_px.new_tensor(values)
    return (shift_px[..., None] - v).abs().argmin(-1)


@dataclass
class ContextMemory:
    """What the dynamics pair conditions on: the context encoder's trunk features (B, S, T0 * N, C) for
    cross-attention and, when the tokenizer blends, the newest context frame in decoder-output space."""
    features: torch.Tensor
    reference: dict[str, torch.Tensor] | None = None
    # model.object_motion's layer logit (B, 1, H, W) of the reference, computed by the first decode that needs it
    # and kept: a rollout decodes every imagined frame of a context against the same reference
    object_layer: torch.Tensor | None = None
    # scene_plate: the scene behind the arm per modality in decoder-output space, and the reference frame's arm
    # (B, 1, H, W) in [0, 1] (where the plate may stand in for the reference; `scene_plate`)
    scene: dict[str, torch.Tensor] | None = None
    scene_arm: torch.Tensor | None = None

    @property
    def batch(self) -> int:
        return self.features.shape[0]

    def repeat_interleave(self, n: int, dim: int = 0) -> ContextMemory:
        """Each batch entry n times in a row (samples of one context), like Tensor.repeat_interleave."""
        if dim != 0:
            raise ValueError('a context memory repeats along the batch only')
        rep = lambda v: None if v is None else v.repeat_interleave(n, 0)  # noqa: E731
        reps = lambda d: None if d is None else {m: rep(v) for m, v in d.items()}  # noqa: E731
        return ContextMemory(rep(self.features), reps(self.reference), rep(self.object_layer), reps(self.scene),
                             rep(self.scene_arm))

    def select(self, index: torch.Tensor | slice) -> ContextMemory:
        sel = lambda v: None if v is None else v[index]  # noqa: E731
        sels = lambda d: None if d is None else {m: sel(v) for m, v in d.items()}  # noqa: E731
        return ContextMemory(sel(self.features), sels(self.reference), sel(self.object_layer), sels(self.scene),
                             sel(self.scene_arm))


@dataclass
class Encoded:
    ids: torch.Tensor      # (B, T, n_tokens) int64
    z_q: torch.Tensor      # (B, T, n_tokens, code_dim)
    vq_loss: torch.Tensor
    perplexity: torch.Tensor
    # object_code: the coded shift of each future frame (B, T, 2), in grid_sample units; its indices are the last
    # code_tokens ids (after the vector-quantized ones, which alone have a z_q)
    shift: torch.Tensor | None = None


class Tokenizer(nn.Module):
    """E_c, D_c, E_p, D_p and the two codebooks. Inputs are the normalized tensors from `prepare`."""

    def __init__(self, cfg: TokenizerConfig):
        super().__init__()
        self.cfg = cfg
        self.context_encoder = Encoder(cfg, dynamics=False)
        self.context_decoder = Decoder(cfg, dynamics=False)
        self.dynamics_encoder = Encoder(cfg, dynamics=True)
        self.dynamics_decoder = Decoder(cfg, dynamics=True)
        self.context_vq = VectorQuantizer(cfg.context_codebook, cfg.code_dim, cfg.commit_beta,
                                          restart_every=cfg.restart_every)
        self.dynamics_vq = VectorQuantizer(cfg.dynamics_codebook, cfg.code_dim, cfg.commit_beta,
                                           restart_every=cfg.restart_every)

    # -- inputs ----------------------------------------------------------------------------------------
    def prepare(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Dataset tensors (B, T, ...) -> normalized model inputs (B, T, C, H, W) per modality."""
        cfg = self.cfg
        out = {'rgb': batch['rgb'].permute(0, 1, 4, 2, 3).float() / 127.5 - 1.0}
        if 'depth' in cfg.modalities:
            d = batch['depth'].float()
            valid = torch.isfinite(d)
            norm = torch.where(valid, (d - cfg.depth_mean) / cfg.depth_std, torch.zeros_like(d))
            out['depth'] = torch.stack([norm, valid.float()], dim=2)
        if 'mask' in cfg.modalities:
            m = batch['robot_mask'].float()
            present = batch['robot_mask_valid'].float()[:, :, None, None].expand_as(m)
            out['mask'] = torch.stack([m * present, present], dim=2)
        return out

    @staticmethod
    def _frames(inputs: dict[str, torch.Tensor], sl: slice) -> tuple[dict[str, torch.Tensor], int, int]:
        any_x = next(iter(inputs.values()))[:, sl]
        b, t = any_x.shape[:2]
        return {m: x[:, sl].flatten(0, 1) for m, x in inputs.items()}, b, t

    # -- context pair ----------------------------------------------------------------------------------
    def encode_context(self, inputs: dict[str, torch.Tensor]) -> tuple[Encoded, ContextMemory]:
        """Context frames (B, T0, ...) -> tokens, and the memory the dynamics pair conditions on: trunk
        features (B, S, T0 * N, C) (S streams: 1 for a fused grid, one per modality otherwise; each stream
        attends to its own context) and, with cfg.reference, the newest context frame."""
        x, b, t = self._frames(inputs, slice(None))
        z_e, feats = self.context_encoder(x)
        q = self.context_vq(z_e)
        features = feats.view(b, t, self.cfg.streams, *feats.shape[1:]).transpose(1, 2).flatten(2, 3)
        ref = reference_outputs({m: v[:, -1] for m, v in inputs.items()}) if self.cfg.reference else None
        memory = ContextMemory(features, ref)
        if self.cfg.scene_plate:
            arm = context_arm(inputs['mask'])
            frames = {m: inputs[m] for m in inputs if m != 'mask'}
            plate, _ = scene_plate(frames, arm)
            behind_object = {m: frames[m] for m in OBJECT_SWAPPED if m in frames}
            if behind_object and self.dynamics_decoder.object_motion:   # the place the object left (`plate_regions`)
                layer = torch.sigmoid(self.object_layer(memory).float())
                plate.update(scene_plate(behind_object, plate_holes(arm, layer))[0])
            memory.scene = reference_outputs(plate)
            memory.scene_arm = arm[:, -1, None].to(features.dtype)
        return self._encoded(q, b, t), memory

    def _expand_memory(self, memory: ContextMemory, k: int) -> torch.Tensor:
        """Features (B, S, L, C) -> (B * k * S, L, C), the batch order of the K future frames' streams."""
        b, s, length, c = memory.features.shape
        return memory.features[:, None].expand(b, k, s, length, c).reshape(b * k * s, length, c)

    @staticmethod
    def _expand_reference(memory: ContextMemory, k: int) -> dict[str, torch.Tensor] | None:
        """Reference (B, C, H, W) per modality -> (B * k, C, H, W): the same frame behind each future frame."""
        if memory.reference is None:
            return None
        return {m: v.repeat_interleave(k, 0) for m, v in memory.reference.items()}

    def decode_context(self, z_q: torch.Tensor) -> dict[str, torch.Tensor]:
        b, t = z_q.shape[:2]
        out = self.context_decoder(self._streams(z_q))
        return {m: v.view(b, t, *v.shape[1:]) for m, v in out.items()}

    # -- dynamics pair ---------------------------------------------------------------------------------
    def encode_dynamics(self, inputs: dict[str, torch.Tensor], memory: ContextMemory) -> Encoded:
        """Future frames (B, K, ...) -> few tokens each, conditioned on the context memory."""
        x, b, k = self._frames(inputs, slice(None))
        z_e, _ = self.dynamics_encoder(x, self._expand_memory(memory, k))
        enc = self._encoded(self.dynamics_vq(z_e), b, k)
        if not self.cfg.object_code:
            return enc
        codes = self.code_object_shift(x, memory, k)                       # (B * K, 2) indices
        enc.shift = self.code_shift(codes).view(b, k, 2)
        enc.ids = torch.cat([enc.ids, codes.view(b, k, 2) + self.cfg.dynamics_codebook], dim=2)
        return enc

    def code_object_shift(self, frames: dict[str, torch.Tensor], memory: ContextMemory, k: int) -> torch.Tensor:
        """object_code: future frames (B * K, C, H, W per modality, normalized inputs) -> the code indices (B * K, 2)
        of the object's shift from the memory's reference (`match_object_shift`, then `quantize_shift`)."""
        cfg = self.cfg
        if memory.reference is None:
            raise ValueError('object_code matches the object against the reference frame; the memory has none')
        with torch.no_grad():
            layer = torch.sigmoid(self.object_layer(memory).detach().float()).repeat_interleave(k, 0)
            px = match_object_shift(self._expand_reference(memory, k), reference_outputs(frames), layer,
                                    cfg.object_code_bins[-1], cfg.object_code_margin)
            return quantize_shift(px, cfg.shift_values)

    def object_layer(self, memory: ContextMemory) -> torch.Tensor:
        """model.object_motion's layer logit of the memory's reference, computed once per context and kept on the
        memory (with its graph: in training, the encode and the decode of one forward share it)."""
        if memory.object_layer is None:
            memory.object_layer = self.dynamics_decoder.object_layer_logit(memory.reference)
        return memory.object_layer

    def code_shift(self, codes: torch.Tensor) -> torch.Tensor:
        """object_code indices (..., 2) -> the shift (..., 2) in grid_sample units (2 = the frame side)."""
        px = codes.new_tensor(self.cfg.shift_values, dtype=torch.float32)[codes]
        return px / (self.cfg.resolution / 2)

    def split_ids(self, ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Future-frame ids (B, K, dynamics_tokens) -> (z_q of the quantized ones, the coded shift or None)."""
        n = self.cfg.quantized_tokens
        if ids.shape[-1] != self.cfg.dynamics_tokens:
            raise ValueError(f'future frames have {self.cfg.dynamics_tokens} tokens each, got {ids.shape[-1]}')
        z_q = self.dynamics_vq.lookup(ids[..., :n])
        if not self.cfg.object_code:
            return z_q, None
        codes = ids[..., n:] - self.cfg.dynamics_codebook
        if codes.numel() and (int(codes.min()) < 0 or int(codes.max()) >= self.cfg.code_vocab):
            raise ValueError(f'object_code ids must lie in [{self.cfg.dynamics_codebook}, {self.cfg.dynamics_vocab})')
        return z_q, self.code_shift(codes)

    def decode_ids(self, ids: torch.Tensor, memory: ContextMemory, outputs: Collection[str] | None = None,
                   known_masks: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Future frames from their token ids (B, K, dynamics_tokens), as a world model predicts them.
        known_masks: the frames' robot masks (B, K, H, W) in [0, 1] where they are known (cfg.scene_plate)."""
        z_q, shift = self.split_ids(ids)
        return self.decode_dynamics(z_q, memory, outputs=outputs, shift=shift, known_masks=known_masks)

    def decode_dynamics(self, z_q: torch.Tensor, memory: ContextMemory, return_content: bool = False,
                        outputs: Collection[str] | None = None, shift: torch.Tensor | None = None,
                        known_masks: torch.Tensor | None = None):
        """Future frames (B, K, ...) per modality (`outputs`: only those); with return_content also the
        pre-blend content. shift: object_code's coded shift (B, K, 2) (`Encoded.shift`), required with it."""
        b, k = z_q.shape[:2]
        dec, layer = self.dynamics_decoder, None
        if dec.object_motion and memory.reference is not None:
            layer = self.object_layer(memory).repeat_interleave(k, 0)
        scene = scene_arm = None
        if memory.scene is not None:   # behind each future frame, as the reference is
            scene = {m: v.repeat_interleave(k, 0) for m, v in memory.scene.items()}
            scene_arm = memory.scene_arm.repeat_interleave(k, 0)
        out, content = dec(self._streams(z_q), self._expand_memory(memory, k), self._expand_reference(memory, k),
                           return_content=True, outputs=outputs, object_layer_logit=layer, scene=scene,
                           scene_arm=scene_arm,
                           known_arm=None if known_masks is None else known_masks.reshape(b * k, 1,
                                                                                          *known_masks.shape[2:]),
                           object_shift=None if shift is None else shift.reshape(b * k, 2))
        per_frame = lambda d: {m: v.view(b, k, *v.shape[1:]) for m, v in d.items()}  # noqa: E731
        out = per_frame(out)
        if return_content:
            warped = content.pop('warped', None)
            content = per_frame(content)
            if warped is not None:
                content['warped'] = per_frame(warped)
            return out, content
        return out

    # -- token ids (what the world model predicts) -----------------------------------------------------
    def context_embed(self, ids: torch.Tensor) -> torch.Tensor:
        return self.context_vq.lookup(ids)

    def dynamics_embed(self, ids: torch.Tensor) -> torch.Tensor:
        """The vector-quantized ids' embeddings (`split_ids` for a whole future frame's ids)."""
        return self.dynamics_vq.lookup(ids)

    # -- helpers ---------------------------------------------------------------------------------------
    def _encoded(self, q, b: int, t: int) -> Encoded:
        """Per-stream (B * T * S, n, D) quantizer output -> (B, T, S * n) token layout."""
        s = self.cfg.streams
        n, d = q.z_q.shape[-2:]
        z = q.z_q.view(b * t, s, n, d).flatten(1, 2).view(b, t, s * n, d)
        ids = q.ids.view(b * t, s * n).view(b, t, s * n)
        return Encoded(ids, z, q.loss, q.perplexity)

    def _streams(self, z_q: torch.Tensor) -> torch.Tensor:
        """(B, T, S * n, D) -> (B * T * S, n, D)."""
        b, t, sn, d = z_q.shape
        s = self.cfg.streams
        return z_q.reshape(b * t * s, sn // s, d)

    def forward(self, inputs: dict[str, torch.Tensor], context_frames: int,
                train_context: bool = True) -> dict[str, object]:
        """Reconstruct context frames [:T0] with (E_c, D_c) and the rest with (E_p, D_p). train_context=False
        (a frozen context pair): the context is only encoded, without gradients, for the dynamics pair."""
        ctx = {m: x[:, :context_frames] for m, x in inputs.items()}
        fut = {m: x[:, context_frames:] for m, x in inputs.items()}
        if train_context:
            enc_c, memory = self.encode_context(ctx)
            out = {'context': self.decode_context(enc_c.z_q), 'context_enc': enc_c}
        else:
            with torch.no_grad():
                _, memory = self.encode_context(ctx)
            out = {}
        if next(iter(fut.values())).shape[1] > 0:
            enc_d = self.encode_dynamics(fut, memory)
            out['dynamics'], content = self.decode_dynamics(enc_d.z_q, memory, return_content=True,
                                                            shift=enc_d.shift)
            out['dynamics_enc'] = enc_d
            if self.cfg.reference:
                if self.cfg.motion:
                    out['dynamics_warped'], out['dynamics_flow'] = content.pop('warped'), content.pop('flow')
                if 'moved_logit' in content:
                    out['dynamics_moved_logit'] = content.pop('moved_logit')
                    out['dynamics_unmoved_rgb'] = content.pop('unmoved_rgb')
                if 'object_layer_logit' in content:   # for loss.object_layer
                    out['dynamics_object_layer_logit'] = content.pop('object_layer_logit')
                    out['dynamics_object_shift'] = content.pop('object_shift')
                out['dynamics_content'] = content
        return out

    def to_physical(self, out: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Decoder outputs -> rgb uint8 (B,T,H,W,3), depth metres NaN invalid (B,T,H,W), mask prob (B,T,H,W)
        (each one that `out` has)."""
        cfg = self.cfg
        res = {}
        if 'rgb' in out:
            res['rgb'] = ((out['rgb'].clamp(-1, 1) + 1) * 127.5).round().to(torch.uint8).permute(0, 1, 3, 4, 2)
        if 'depth' in out:
            d = out['depth'][:, :, 0].float() * cfg.depth_std + cfg.depth_mean
            valid = out['depth'][:, :, 1] > 0
            res['depth'] = torch.where(valid & (d > 0), d, torch.full_like(d, float('nan')))
        if 'mask' in out:
            res['mask'] = torch.sigmoid(out['mask'][:, :, 0].float())
        return res


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())

