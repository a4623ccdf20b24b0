"""Transformer building blocks shared by the tokenizer and the world model (LLaMA style, plain torch).

RMSNorm, SwiGLU feed-forward, multi-head attention on `scaled_dot_product_attention` (self or cross), and
a pre-norm block that can add a cross-attention sub-layer.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class RMSNorm(nn.Module):
    def __init__(self, dim: int, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x32 = x.float()
        return (x32 * torch.rsqrt(x32.pow(2).mean(-1, keepdim=True) + self.eps)).type_as(x) * self.weight


class SwiGLU(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.w1 = nn.Linear(dim, hidden, bias=False)
        self.w3 = nn.Linear(dim, hidden, bias=False)
        self.w2 = nn.Linear(hidden, dim, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.w2(F.silu(self.w1(x)) * self.w3(x))


class Attention(nn.Module):
    """Multi-head attention; `kv=None` is self-attention. No positional encoding here (added by callers)."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        if dim % heads:
            raise ValueError(f'width {dim} is not divisible by heads {heads}')
        self.heads = heads
        self.q = nn.Linear(dim, dim, bias=False)
        self.kv = nn.Linear(dim, 2 * dim, bias=False)
        self.out = nn.Linear(dim, dim, bias=False)

    def forward(self, x: torch.Tensor, kv: torch.Tensor | None = None) -> torch.Tensor:
        b, n, c = x.shape
        src = x if kv is None else kv
        q = self.q(x).view(b, n, self.heads, c // self.heads).transpose(1, 2)
        k, v = self.kv(src).view(b, src.shape[1], 2, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(q, k, v)
        return self.out(y.transpose(1, 2).reshape(b, n, c))


class Block(nn.Module):
    """Pre-norm transformer block: self-attention, optional cross-attention to a memory, SwiGLU."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float = 2.0, cross: bool = False):
        super().__init__()
        self.norm1 = RMSNorm(dim)
        self.attn = Attention(dim, heads)
        self.cross = cross
        if cross:
            self.norm_x = RMSNorm(dim)
            self.norm_mem = RMSNorm(dim)
            self.xattn = Attention(dim, heads)
        self.norm2 = RMSNorm(dim)
        self.mlp = SwiGLU(dim, int(dim * mlp_ratio))

    def forward(self, x: torch.Tensor, memory: torch.Tensor | None = None) -> torch.Tensor:
        x = x + self.attn(self.norm1(x))
        if self.cross:
            if memory is None:
                raise ValueError('this block cross-attends and needs a memory')
            x = x + self.xattn(self.norm_x(x), self.norm_mem(memory))
        return x + self.mlp(self.norm2(x))


class CrossAttention(nn.Module):
    """Residual cross-attention `x + attn(norm(x), norm(context))`: queries from x, keys/values from context."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.norm_q = RMSNorm(dim)
        self.norm_kv = RMSNorm(dim)
        self.attn = Attention(dim, heads)

    def forward(self, x: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        return x + self.attn(self.norm_q(x), self.norm_kv(context))


class FewOutConv2d(nn.Conv2d):
    """A 3x3 'same' convolution with few output channels (the decoder's pixel heads: 1-3), with an inference
    path that is ~2-3x faster on CPU: oneDNN runs such a convolution at batch > 1 far below its arithmetic
    cost (1.5 ms for 32 -> 1 channels at 4 x 64 x 64 here), so without autograd it is one GEMM over the input
    channels for all 9 taps and 9 shifted adds (equal up to float rounding, ~1e-6 relative). Training, and
    any other shape of convolution, use nn.Conv2d. Parameters and state dict are nn.Conv2d's."""

    FAST_MAX_OUT = 4

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if (torch.is_grad_enabled() or x.device.type != 'cpu' or x.dim() != 4 or self.kernel_size != (3, 3)
                or self.padding != (1, 1) or self.stride != (1, 1) or self.dilation != (1, 1) or self.groups != 1
                or self.out_channels > self.FAST_MAX_OUT):
            return super().forward(x)
        n, c, h, w = x.shape
        k = self.out_channels
        # rows: (dy, dx, out channel); contiguous, or matmul takes a strided path ~10x slower on CPU
        taps = self.weight.permute(2, 3, 0, 1).reshape(9 * k, c).contiguous()
        z = F.pad(torch.matmul(taps, x.reshape(n, c, h * w)).view(n, 9, k, h, w), (1, 1, 1, 1))
        out = z[:, 0, :, 0:h, 0:w].clone()
        for t in range(1, 9):
            dy, dx = divmod(t, 3)
            out += z[:, t, :, dy:dy + h, dx:dx + w]
        if self.bias is not None:
            out += self.bias.view(1, k, 1, 1)
        return out
