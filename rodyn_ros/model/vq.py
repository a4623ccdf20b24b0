"""Vector quantization with a cosine-similarity codebook, commitment loss and dead-code restart.

Choice (documented in docs/model.md): codes and encoder outputs are l2-normalised and matched by cosine
similarity (as in ViT-VQGAN), which keeps codes on the unit sphere where restarts land among live codes.
Usage is tracked as an exponential moving average of assignment frequencies; codes used less than
`dead_fraction` times the uniform rate (1 / codebook_size) are re-initialised from random encoder outputs
of the current batch every `restart_every` training steps (under DDP, usage is all-reduced and rank 0's new
codes are broadcast, so codebooks stay identical).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import nn


@dataclass
class VQOutput:
    z_q: torch.Tensor       # (..., D) quantized vectors, straight-through gradients
    ids: torch.Tensor       # (...,) int64 code indices
    loss: torch.Tensor      # codebook + beta * commitment
    perplexity: torch.Tensor


class VectorQuantizer(nn.Module):
    def __init__(self, codebook_size: int, dim: int, beta: float = 0.25, usage_decay: float = 0.99,
                 dead_fraction: float = 0.03, restart_every: int = 200):
        super().__init__()
        self.codebook_size, self.dim, self.beta = codebook_size, dim, beta
        self.usage_decay, self.dead_fraction, self.restart_every = usage_decay, dead_fraction, restart_every
        self.embed = nn.Parameter(F.normalize(torch.randn(codebook_size, dim), dim=-1))
        self.register_buffer('usage', torch.full((codebook_size,), 1.0 / codebook_size))
        self.register_buffer('steps', torch.zeros((), dtype=torch.long))

    def codes(self) -> torch.Tensor:
        return F.normalize(self.embed, dim=-1)

    def lookup(self, ids: torch.Tensor) -> torch.Tensor:
        return F.embedding(ids, self.codes())

    def forward(self, z: torch.Tensor) -> VQOutput:
        shape = z.shape
        flat = F.normalize(z.reshape(-1, self.dim).float(), dim=-1)
        codes = self.codes().float()
        ids = (flat @ codes.t()).argmax(dim=-1)
        z_q = codes[ids]
        loss = F.mse_loss(z_q, flat.detach()) + self.beta * F.mse_loss(flat, z_q.detach())
        z_st = flat + (z_q - flat).detach()
        counts = torch.bincount(ids, minlength=self.codebook_size).float()
        probs = counts / counts.sum().clamp(min=1)
        perplexity = torch.exp(-(probs * torch.log(probs.clamp(min=1e-10))).sum())
        if self.training:
            self._track(counts, flat)
        return VQOutput(z_st.reshape(shape).to(z.dtype), ids.reshape(shape[:-1]), loss, perplexity)

    @torch.no_grad()
    def _track(self, counts: torch.Tensor, flat: torch.Tensor) -> None:
        if dist.is_available() and dist.is_initialized():
            dist.all_reduce(counts)
        self.usage.mul_(self.usage_decay).add_(counts / counts.sum().clamp(min=1), alpha=1 - self.usage_decay)
        self.steps += 1
        if self.restart_every and int(self.steps) % self.restart_every == 0:
            dead = self._dead()
            n = int(dead.sum())
            if n:
                picks = flat[torch.randint(0, flat.shape[0], (n,), device=flat.device)]
                new = self.embed.data.clone()
                new[dead] = picks.to(new.dtype) + 0.01 * torch.randn_like(picks).to(new.dtype)
                if dist.is_available() and dist.is_initialized():
                    dist.broadcast(new, src=0)
                self.embed.data.copy_(new)
                self.usage[dead] = 1.0 / self.codebook_size

    def _dead(self) -> torch.Tensor:
        return self.usage < self.dead_fraction / self.codebook_size

    def active_fraction(self) -> float:
        """Share of codes in use (what the progress bar and validation report)."""
        return float((~self._dead()).float().mean())
