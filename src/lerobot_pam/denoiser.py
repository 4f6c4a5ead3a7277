"""The joint sketch/action transformer denoiser (Section 3.3, Appendix B.1).

Tokens: [M-1 sketch coefficients | H action steps], each stream with its own input
projection, learned positional embedding and output head; sketch tokens also get a learned
type embedding. Blocks are adaLN-zero (DiT): the stream's noise-level embedding modulates the
normalized self-attention and feed-forward inputs and gates the self-attention,
observation cross-attention and feed-forward residuals; modulations and heads start at zero,
and the final norm is level-conditioned too.

Masks (True = may attend), built once:
  block_causal   sketch m reads sketch <= m; action j reads every sketch token and action <= j
  auxiliary_only as block_causal, but actions read no sketch token
  bidirectional  every target token reads every target token
Memory: sketch queries read all observation steps; action j reads observation steps <= j
(action 0 is aligned with the first observation step), except `bidirectional` (all).

Per-call work is kept to what changes between sampler calls: the masks are additive float
biases built once, each block's cross-attention keys/values of the observation memory can be
computed once per chunk (`prepare_memory`) and reused by all K + k_lead calls, and a stream's
modulation is computed on its one row and gathered to its tokens. All of it gives the same
numbers as the plain formulation.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn


def target_masks(num_sketch: int, horizon: int, num_obs: int, attention: str) -> tuple[Tensor, Tensor]:
    """Self-attention mask (T, T) and memory mask (T, num_obs) for T = num_sketch + horizon tokens.

    Paper: Sec. 3.3 / App. B.1 (block-causal mask, observation memory mask); Table 5 (the other two).
    """
    total = num_sketch + horizon
    position = torch.arange(total)
    is_sketch = position < num_sketch
    causal = position[:, None] >= position[None, :]  # within-stream order follows token order
    same_stream = is_sketch[:, None] == is_sketch[None, :]
    action_reads_sketch = ~is_sketch[:, None] & is_sketch[None, :]
    if attention == "bidirectional":
        self_mask = torch.ones(total, total, dtype=torch.bool)
        memory_mask = torch.ones(total, num_obs, dtype=torch.bool)
        return self_mask, memory_mask
    self_mask = causal & same_stream
    if attention == "block_causal":
        self_mask = self_mask | action_reads_sketch
    elif attention != "auxiliary_only":
        raise ValueError(f"Unknown attention pattern {attention!r}.")
    action_step = (position - num_sketch).clamp(min=0)  # (T,)
    memory_mask = is_sketch[:, None] | (torch.arange(num_obs)[None, :] <= action_step[:, None])
    return self_mask, memory_mask


def stream_index(stream_sizes: list[int]) -> Tensor:
    """Token -> stream id (T,), e.g. [11, 16] -> 11 zeros then 16 ones."""
    return torch.repeat_interleave(torch.arange(len(stream_sizes)), torch.tensor(stream_sizes))


def broadcast_streams(per_stream: Tensor, index: Tensor) -> Tensor:
    """(B, n_streams, C) -> (B, T, C): each stream's row gathered to its tokens (index from stream_index)."""
    return per_stream.index_select(1, index)


def attention_bias(mask: Tensor) -> Tensor:
    """Boolean mask (True = may attend) -> the additive bias scaled_dot_product_attention applies (0 / -inf)."""
    return torch.zeros(mask.shape).masked_fill(~mask, float("-inf"))


def level_embedding(levels: Tensor, dim: int, max_period: float = 10_000.0) -> Tensor:
    """Sinusoidal embedding of scalar noise levels (B,) -> (B, dim)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=levels.device) / half)
    angles = levels.float()[:, None] * freqs[None]
    return torch.cat([angles.cos(), angles.sin()], dim=-1)


class LevelEmbedder(nn.Module):
    """Sinusoid + MLP embedding of one stream's noise levels. Paper: App. B.1 (each stream's timestep embedded separately)."""

    def __init__(self, dim: int, frequency_dim: int = 256):
        super().__init__()
        self.frequency_dim = frequency_dim
        self.mlp = nn.Sequential(nn.Linear(frequency_dim, dim), nn.SiLU(), nn.Linear(dim, dim))

    def forward(self, levels: Tensor) -> Tensor:  # (B,) -> (B, D)
        return self.mlp(level_embedding(levels, self.frequency_dim))


class Attention(nn.Module):
    def __init__(self, dim: int, n_heads: int, dropout: float):
        super().__init__()
        self.n_heads, self.dropout = n_heads, dropout
        self.query = nn.Linear(dim, dim)
        self.key_value = nn.Linear(dim, 2 * dim)
        self.out = nn.Linear(dim, dim)

    def keys_values(self, context: Tensor) -> tuple[Tensor, Tensor]:
        """context (B, S, D) -> keys, values (B, h, S, D/h)."""
        key, value = self.key_value(context).chunk(2, dim=-1)
        return self._heads(key), self._heads(value)

    def forward(self, x: Tensor, context: Tensor | tuple[Tensor, Tensor], bias: Tensor) -> Tensor:
        """x (B, T, D) attends context (B, S, D), or its precomputed keys_values, with additive bias (T, S)."""
        key, value = self.keys_values(context) if isinstance(context, Tensor) else context
        dropout = self.dropout if self.training else 0.0
        attended = F.scaled_dot_product_attention(
            self._heads(self.query(x)), key, value, attn_mask=bias, dropout_p=dropout
        )
        return self.out(attended.transpose(1, 2).flatten(2))

    def _heads(self, t: Tensor) -> Tensor:  # (B, n, D) -> (B, h, n, D/h)
        return t.unflatten(-1, (self.n_heads, -1)).transpose(1, 2)


class AdaLNZeroBlock(nn.Module):
    """Decoder block: self-attention, observation cross-attention, feed-forward. Paper: App. B.1 (adaLN-zero)."""

    def __init__(self, dim: int, n_heads: int, ff_multiplier: int, dropout: float):
        super().__init__()
        self.norm_self = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.self_attention = Attention(dim, n_heads, dropout)
        self.norm_cross = nn.LayerNorm(dim)
        self.cross_attention = Attention(dim, n_heads, dropout)
        self.norm_ff = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.feed_forward = nn.Sequential(
            nn.Linear(dim, ff_multiplier * dim),
            nn.GELU(approximate="tanh"),
            nn.Linear(ff_multiplier * dim, dim),
        )
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 7 * dim))
        nn.init.zeros_(self.modulation[-1].weight)
        nn.init.zeros_(self.modulation[-1].bias)

    def forward(
        self, x: Tensor, stream_cond: Tensor, index: Tensor, memory, self_bias: Tensor, memory_bias: Tensor
    ) -> Tensor:
        """x (B, T, D); stream_cond (B, n_streams, D); index (T,) token -> stream; memory (B, S, D) or
        this block's precomputed cross-attention keys_values; biases (T, T) and (T, S).

        The modulation depends only on a stream's level, so it is computed (1 + scale included) on
        one row per stream and gathered to that stream's tokens: the same numbers as per token.
        """
        shift_sa, scale_sa, gate_sa, gate_ca, shift_ff, scale_ff, gate_ff = self.modulation(
            stream_cond
        ).chunk(7, dim=-1)
        per_stream = (
            shift_sa,
            1 + scale_sa,
            gate_sa,
            gate_ca,
            shift_ff,
            1 + scale_ff,
            gate_ff,
        )  # (B, n_streams, D) each
        modulation = broadcast_streams(torch.cat(per_stream, dim=-1), index)  # (B, T, 7D)
        shift_sa, scale_sa, gate_sa, gate_ca, shift_ff, scale_ff, gate_ff = modulation.chunk(7, dim=-1)
        h = self.norm_self(x) * scale_sa + shift_sa
        x = x + gate_sa * self.self_attention(h, h, self_bias)
        x = x + gate_ca * self.cross_attention(self.norm_cross(x), memory, memory_bias)
        h = self.norm_ff(x) * scale_ff + shift_ff
        return x + gate_ff * self.feed_forward(h)


class FinalLayer(nn.Module):
    """Level-conditioned final norm. Paper: App. B.1 (time-conditioned final normalization)."""

    def __init__(self, dim: int):
        super().__init__()
        self.norm = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 2 * dim))
        nn.init.zeros_(self.modulation[-1].weight)
        nn.init.zeros_(self.modulation[-1].bias)

    def forward(self, x: Tensor, stream_cond: Tensor, index: Tensor) -> Tensor:
        shift, scale = self.modulation(stream_cond).chunk(2, dim=-1)  # (B, n_streams, D)
        shift, scale = broadcast_streams(torch.cat([shift, 1 + scale], dim=-1), index).chunk(2, dim=-1)
        return self.norm(x) * scale + shift


class ObservationMemory(nn.Module):
    """Per-step observation features -> cross-attention memory: project, + position, position-wise MLP.

    Paper: App. B.1 (observation memory, no temporal mixing).
    """

    def __init__(self, feature_dim: int, dim: int, num_obs: int):
        super().__init__()
        self.project = nn.Linear(feature_dim, dim)
        self.position = nn.Parameter(torch.zeros(num_obs, dim))
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.Mish(), nn.Linear(4 * dim, dim))
        nn.init.normal_(self.position, std=0.02)

    def forward(self, features: Tensor) -> Tensor:  # (B, S, F) -> (B, S, D)
        return self.mlp(self.project(features) + self.position)


class JointDenoiser(nn.Module):
    """f_theta(Z^gamma_Z, A^gamma_A, gamma_Z, gamma_A, memory) -> (u_Z, u_A).

    Paper: Sec. 3.3, App. B.1 (two token streams, shared decoder, separate zero-initialized heads).
    """

    def __init__(
        self,
        action_dim: int,
        horizon: int,
        obs_feature_dim: int,
        num_obs: int,
        sketch_dim: int | None,
        num_sketch_tokens: int,
        dim: int = 256,
        n_layers: int = 8,
        n_heads: int = 4,
        ff_multiplier: int = 4,
        dropout: float = 0.01,
        attention: str = "block_causal",
    ):
        super().__init__()
        self.use_sketch = sketch_dim is not None and num_sketch_tokens > 0
        self.sketch_reads_actions = attention == "bidirectional"
        self.num_sketch = num_sketch_tokens if self.use_sketch else 0
        self.memory = ObservationMemory(obs_feature_dim, dim, num_obs)
        self.action_in = nn.Linear(action_dim, dim)
        self.action_position = nn.Parameter(torch.empty(horizon, dim).normal_(std=0.02))
        self.action_level = LevelEmbedder(dim)
        self.action_out = nn.Linear(dim, action_dim)
        if self.use_sketch:
            self.sketch_in = nn.Linear(sketch_dim, dim)
            self.sketch_position = nn.Parameter(torch.empty(num_sketch_tokens, dim).normal_(std=0.02))
            self.sketch_type = nn.Parameter(torch.empty(dim).normal_(std=0.02))
            self.sketch_level = LevelEmbedder(dim)
            self.sketch_out = nn.Linear(dim, sketch_dim)
        self.blocks = nn.ModuleList(
            AdaLNZeroBlock(dim, n_heads, ff_multiplier, dropout) for _ in range(n_layers)
        )
        self.final = FinalLayer(dim)
        for head in [self.action_out] + ([self.sketch_out] if self.use_sketch else []):
            nn.init.zeros_(head.weight)
            nn.init.zeros_(head.bias)
        self_mask, memory_mask = target_masks(self.num_sketch, horizon, num_obs, attention)
        self.register_buffer("self_bias", attention_bias(self_mask), persistent=False)
        self.register_buffer("memory_bias", attention_bias(memory_mask), persistent=False)
        self.stream_sizes = [self.num_sketch, horizon] if self.use_sketch else [horizon]
        self.register_buffer("stream_index", stream_index(self.stream_sizes), persistent=False)
        self.register_buffer("sketch_index", torch.zeros(self.num_sketch, dtype=torch.long), persistent=False)

    def encode_memory(self, obs_features: Tensor) -> Tensor:
        return self.memory(obs_features)

    def prepare_memory(self, memory: Tensor) -> list[tuple[Tensor, Tensor]]:
        """memory (B, S, D) -> each block's cross-attention keys and values, once per chunk for all calls."""
        return [block.cross_attention.keys_values(memory) for block in self.blocks]

    def _memory_per_block(self, memory) -> list:
        return self.prepare_memory(memory) if isinstance(memory, Tensor) else memory

    def forward(
        self,
        sketch: Tensor | None,  # (B, M-1, d_q) noisy normalized coefficients, or None
        action: Tensor,  # (B, H, d_a) noisy normalized actions
        sketch_level: Tensor | None,  # (B,) network levels of the sketch stream (objective.network_level)
        action_level: Tensor,  # (B,) network levels of the action stream
        memory,  # (B, S, D) from encode_memory, or prepare_memory's per-block keys/values
    ) -> tuple[Tensor | None, Tensor]:
        tokens = self.action_in(action) + self.action_position  # (B, H, D)
        stream_cond = self.action_level(action_level)[:, None]  # (B, 1, D)
        if self.use_sketch:
            sketch_tokens = self.sketch_in(sketch) + self.sketch_position + self.sketch_type  # (B, M-1, D)
            tokens = torch.cat([sketch_tokens, tokens], dim=1)  # (B, T, D)
            stream_cond = torch.cat(
                [self.sketch_level(sketch_level)[:, None], stream_cond], dim=1
            )  # (B, 2, D)
        for block, block_memory in zip(self.blocks, self._memory_per_block(memory), strict=True):
            tokens = block(
                tokens, stream_cond, self.stream_index, block_memory, self.self_bias, self.memory_bias
            )
        tokens = self.final(tokens, stream_cond, self.stream_index)
        # contiguous slices: on a strided input, matmul's folding (hence float rounding) depends on
        # whether the weight requires grad, which would make an EMA copy round unlike the same weights
        u_action = self.action_out(tokens[:, self.num_sketch :].contiguous())
        u_sketch = self.sketch_out(tokens[:, : self.num_sketch].contiguous()) if self.use_sketch else None
        return u_sketch, u_action

    def forward_sketch(self, sketch: Tensor, sketch_level: Tensor, memory) -> Tensor:
        """Sketch outputs alone (B, M-1, d_q), for calls whose action output is unused.

        Exact wherever sketch tokens read no action token (block_causal, auxiliary_only): the same
        keys, masks and modulation as in the joint pass, without the action tokens' work.
        """
        if not self.use_sketch or self.sketch_reads_actions:
            raise ValueError("forward_sketch needs sketch tokens that read no action token.")
        size = self.num_sketch
        tokens = self.sketch_in(sketch) + self.sketch_position + self.sketch_type  # (B, M-1, D)
        stream_cond = self.sketch_level(sketch_level)[:, None]  # (B, 1, D)
        self_bias, memory_bias = self.self_bias[:size, :size], self.memory_bias[:size]
        for block, block_memory in zip(self.blocks, self._memory_per_block(memory), strict=True):
            tokens = block(tokens, stream_cond, self.sketch_index, block_memory, self_bias, memory_bias)
        return self.sketch_out(self.final(tokens, stream_cond, self.sketch_index))
