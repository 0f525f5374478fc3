"""Asymmetric causal transformer denoiser of action sequences (seed Sec. 4.3, App. B.2).

Tokens: the T noised actions (linear embedding + learned position + the diffusion-step
embedding). Memory, computed once per policy step and shared by every denoising step: T_o
observation tokens (z^obs of frames 0..T_o-1, globally visible) and, unless the variant drops them,
L proximity tokens: the gated z^prox of the observation frames and, with proximity along the
horizon, of the frames after (predicted by the FDM). Pre-LayerNorm decoder layers: masked
self-attention over the actions, cross-attention to the memory, MLP.

Time mapping (window frames): action step s is the action of window frame s, observation token
j belongs to frame j (j < T_o; frame T_o - 1 is the current one), proximity token j to frame j
(j < L). The causal memory mask lets action step s see proximity token j only when j <= s; with causal
self-attention (diffusion_policy's ``causal_attn``) no information from a later proximity token
reaches an earlier action step through another token. Masks are registered boolean buffers,
True = may attend (the ``scaled_dot_product_attention`` convention).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from pipelines.learning.models.fdm import timestep_embedding


def memory_mask(
    horizon: int, obs_horizon: int, proximity: bool, causal: bool, prox_tokens: int | None = None
) -> torch.Tensor:
    """(T, M) allowed-mask: observation columns always; proximity column j (of ``prox_tokens``, default
    T_o) iff j <= s (when causal)."""
    obs = torch.ones(horizon, obs_horizon, dtype=torch.bool)
    if not proximity:
        return obs
    L = obs_horizon if prox_tokens is None else prox_tokens
    s = torch.arange(horizon)[:, None]
    j = torch.arange(L)[None, :]
    prox = (j <= s) if causal else torch.ones(horizon, L, dtype=torch.bool)
    return torch.cat([obs, prox], dim=1)


def self_mask(horizon: int, causal: bool) -> torch.Tensor:
    """(T, T) allowed-mask of the action self-attention: lower triangle when causal."""
    full = torch.ones(horizon, horizon, dtype=torch.bool)
    return torch.tril(full) if causal else full


class DecoderLayer(nn.Module):
    """Pre-LN: x += SelfAttn(LN x); x += CrossAttn(LN x, memory K/V); x += MLP(LN x)."""

    def __init__(self, dim: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.heads, self.dropout = heads, dropout
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(dim), nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.self_out = nn.Linear(dim, dim)
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.cross_out = nn.Linear(dim, dim)
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(), nn.Linear(4 * dim, dim))

    def _split(self, x: torch.Tensor) -> torch.Tensor:
        B, L, D = x.shape
        return x.view(B, L, self.heads, D // self.heads).transpose(1, 2)

    def memory_kv(self, memory: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Keys and values (B, H, M, D/H) of the memory tokens, reused by every denoising step."""
        k, v = self.kv(memory).chunk(2, dim=-1)
        return self._split(k), self._split(v)

    def forward(
        self,
        x: torch.Tensor,
        kv: tuple[torch.Tensor, torch.Tensor],
        self_allowed: torch.Tensor,
        memory_allowed: torch.Tensor,
        want_weights: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        B, T, D = x.shape
        p = self.dropout if self.training else 0.0
        q, k, v = (self._split(t) for t in self.qkv(self.norm1(x)).chunk(3, dim=-1))
        h = F.scaled_dot_product_attention(q, k, v, attn_mask=self_allowed, dropout_p=p)
        x = x + self.self_out(h.transpose(1, 2).reshape(B, T, D))
        q = self._split(self.q(self.norm2(x)))
        mk, mv = kv
        weights = None
        if want_weights:
            scores = (q @ mk.transpose(-1, -2)) / math.sqrt(q.shape[-1])
            weights = scores.masked_fill(~memory_allowed, float("-inf")).softmax(dim=-1)  # (B, H, T, M)
            h = weights @ mv
        else:
            h = F.scaled_dot_product_attention(q, mk, mv, attn_mask=memory_allowed, dropout_p=p)
        x = x + self.cross_out(h.transpose(1, 2).reshape(B, T, D))
        return x + self.mlp(self.norm3(x)), weights


class TransformerDenoiser(nn.Module):
    """epsilon_theta(A_k, k | z^obs, z^prox): ``prepare`` builds the memory, ``forward`` denoises."""

    def __init__(
        self,
        action_dim: int,
        obs_dim: int,
        prox_dim: int,
        horizon: int,
        obs_horizon: int,
        layers: int = 8,
        heads: int = 8,
        dim: int = 256,
        dropout: float = 0.1,
        causal: bool = True,
        prox_tokens: int | None = None,
    ) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"embedding {dim} is not divisible by {heads} heads")
        self.dim, self.obs_horizon, self.proximity = dim, obs_horizon, prox_dim > 0
        self.action_in = nn.Linear(action_dim, dim)
        self.position = nn.Parameter(torch.zeros(1, horizon, dim))
        self.time = nn.Sequential(nn.Linear(dim, 4 * dim), nn.Mish(), nn.Linear(4 * dim, dim))
        self.obs_in = nn.Linear(obs_dim, dim)
        self.prox_in = nn.Linear(prox_dim, dim) if self.proximity else None
        prox_tokens = obs_horizon if prox_tokens is None else prox_tokens
        memory = obs_horizon + (prox_tokens if self.proximity else 0)
        self.memory_position = nn.Parameter(torch.zeros(1, memory, dim))
        self.memory_mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.Mish(), nn.Linear(4 * dim, dim))
        self.layers = nn.ModuleList(DecoderLayer(dim, heads, dropout) for _ in range(layers))
        self.out_norm = nn.LayerNorm(dim)
        self.out = nn.Linear(dim, action_dim)
        self.register_buffer("self_allowed", self_mask(horizon, causal))
        self.register_buffer("memory_allowed", memory_mask(horizon, obs_horizon, self.proximity, causal, prox_tokens))
        nn.init.normal_(self.position, std=0.02)
        nn.init.normal_(self.memory_position, std=0.02)

    def prepare(self, z_obs: torch.Tensor, z_prox: torch.Tensor | None) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per-layer memory K/V from z^obs (B, T_o, D) and gated z^prox (B, L, P) (None without proximity)."""
        tokens = [self.obs_in(z_obs)]
        if self.proximity:
            tokens.append(self.prox_in(z_prox))
        memory = torch.cat(tokens, dim=1) + self.memory_position
        memory = memory + self.memory_mlp(memory)
        return [layer.memory_kv(memory) for layer in self.layers]

    def forward(
        self,
        x: torch.Tensor,
        k: torch.Tensor,
        cond: list[tuple[torch.Tensor, torch.Tensor]],
        want_weights: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Noise estimate (B, T, A) of noised actions x (B, T, A) at steps k (B,); with ``want_weights``
        also the cross-attention weights averaged over layers and heads (B, T, M)."""
        h = self.action_in(x) + self.position + self.time(timestep_embedding(k, self.dim))[:, None]
        total = None
        for layer, kv in zip(self.layers, cond, strict=True):
            h, w = layer(h, kv, self.self_allowed, self.memory_allowed, want_weights)
            if w is not None:
                total = w.mean(dim=1) if total is None else total + w.mean(dim=1)
        eps = self.out(self.out_norm(h))
        return eps, (total / len(self.layers) if total is not None else None)
