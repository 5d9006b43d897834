"""Conditional 1-D temporal U-Net with FiLM conditioning, as in Diffusion Policy and DP3.

This is the denoising network of the stage-III policy: it maps a noisy action sequence ``A^k``
(B, horizon, action_dim), the diffusion step ``k`` and a global condition vector (the encoded point-cloud
and proprioception of the observation steps, concatenated with the frozen pooled language embedding ``c_l``)
to a prediction of the same shape (the clean sequence or the noise, depending on the scheduler's
``prediction_type``).

Why it is written here rather than taken from diffusers: ``diffusers.UNet1DModel`` is the Dance-Diffusion /
Diffuser-planner U-Net; it has no per-block FiLM conditioning on an arbitrary global condition vector, no
GroupNorm+Mish ``Conv1dBlock`` residual blocks with a kernel-5 layout, and its down/up-sampling layout differs
from the ``ConditionalUnet1D`` of Diffusion Policy (Chi et al., 2023) that DP3 (Ze et al., 2024) uses. To keep
checkpoints and behaviour faithful to DP3, the architecture is re-implemented here:

* ``Conv1dBlock``: Conv1d(kernel_size, "same" padding) -> GroupNorm(n_groups) -> Mish.
* ``ConditionalResidualBlock1D``: two ``Conv1dBlock`` s; between them the feature map is modulated by FiLM,
  ``h = scale * h + bias`` with (scale, bias) = Linear(Mish(cond)); a 1x1 conv residual when channels change.
* Diffusion-step embedding: sinusoidal (dim ``diffusion_step_embed_dim``) -> Linear(d, 4d) -> Mish -> Linear(4d, d).
  The FiLM condition of every block is ``step_embedding ++ global_cond``.
* Encoder: per level two residual blocks then a stride-2 Conv1d downsample (not after the last level);
  two mid blocks; decoder: per level (skip-concat) two residual blocks then a ConvTranspose1d upsample;
  final ``Conv1dBlock`` + 1x1 Conv1d to ``input_dim``.

With ``len(down_dims) == L`` the temporal length is halved ``L - 1`` times, so ``horizon`` must be divisible by
``2 ** (L - 1)`` (16 works for L <= 5; the paper preset has L = 3: 16 -> 8 -> 4 -> 8 -> 16).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

__all__ = [
    "SinusoidalPosEmb",
    "Conv1dBlock",
    "Downsample1d",
    "Upsample1d",
    "ConditionalResidualBlock1D",
    "ConditionalUnet1D",
]


class SinusoidalPosEmb(nn.Module):
    """Sinusoidal embedding of a (possibly fractional) diffusion step.

    Input (B,) steps; output (B, dim) = [sin(k * w_i), cos(k * w_i)] with w_i = 10000^(-i / (dim/2 - 1)).
    """

    def __init__(self, dim: int) -> None:
        super().__init__()
        if dim < 4 or dim % 2 != 0:
            raise ValueError(f"SinusoidalPosEmb: dim must be an even integer >= 4, got {dim}")
        self.dim = dim

    def forward(self, x: Tensor) -> Tensor:
        half = self.dim // 2
        scale = math.log(10000.0) / (half - 1)
        freqs = torch.exp(torch.arange(half, device=x.device, dtype=torch.float32) * -scale)
        args = x.to(torch.float32)[:, None] * freqs[None, :]
        return torch.cat((args.sin(), args.cos()), dim=-1)


class Conv1dBlock(nn.Module):
    """Conv1d -> GroupNorm -> Mish. (B, C_in, T) -> (B, C_out, T)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, *, n_groups: int = 8) -> None:
        super().__init__()
        if kernel_size % 2 != 1:
            raise ValueError(f"Conv1dBlock: kernel_size must be odd to keep the length, got {kernel_size}")
        if out_channels % n_groups != 0:
            raise ValueError(f"Conv1dBlock: out_channels {out_channels} is not divisible by n_groups {n_groups}")
        self.block = nn.Sequential(
            nn.Conv1d(in_channels, out_channels, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, out_channels),
            nn.Mish(),
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.block(x)


class Downsample1d(nn.Module):
    """Stride-2 Conv1d (kernel 3, padding 1): (B, C, T) -> (B, C, ceil(T / 2))."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.conv = nn.Conv1d(dim, dim, 3, stride=2, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        return self.conv(x)


class Upsample1d(nn.Module):
    """ConvTranspose1d (kernel 4, stride 2, padding 1): (B, C, T) -> (B, C, 2T)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.conv = nn.ConvTranspose1d(dim, dim, 4, stride=2, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        return self.conv(x)


class ConditionalResidualBlock1D(nn.Module):
    """Residual block with FiLM: (B, C_in, T), cond (B, cond_dim) -> (B, C_out, T)."""

    def __init__(
        self, in_channels: int, out_channels: int, cond_dim: int, *, kernel_size: int = 5, n_groups: int = 8
    ) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(
            [
                Conv1dBlock(in_channels, out_channels, kernel_size, n_groups=n_groups),
                Conv1dBlock(out_channels, out_channels, kernel_size, n_groups=n_groups),
            ]
        )
        self.out_channels = out_channels
        # FiLM: predict a per-channel scale and bias from the condition.
        self.cond_encoder = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, out_channels * 2))
        self.residual_conv: nn.Module = (
            nn.Conv1d(in_channels, out_channels, 1) if in_channels != out_channels else nn.Identity()
        )

    def film(self, cond: Tensor) -> Tensor:
        """FiLM parameters (N, 2, C_out, 1) — [:, 0] scale, [:, 1] bias — from cond (N, cond_dim)."""
        return self.cond_encoder(cond).reshape(cond.shape[0], 2, self.out_channels, 1)

    def forward(self, x: Tensor, cond: Tensor | None = None, *, film: Tensor | None = None) -> Tensor:
        """x (B, C_in, T) and either cond (B, cond_dim) or precomputed ``film`` (B, 2, C_out, 1)."""
        if film is None:
            if cond is None:
                raise ValueError("ConditionalResidualBlock1D: pass cond or film")
            film = self.film(cond)
        out = self.blocks[0](x)
        out = film[:, 0] * out + film[:, 1]
        out = self.blocks[1](out)
        return out + self.residual_conv(x)


class ConditionalUnet1D(nn.Module):
    """DP3 / Diffusion-Policy temporal U-Net with FiLM conditioning.

    Args:
        input_dim: channels of the denoised sequence (the action dimension, 7 for the PiPer).
        global_cond_dim: size of the global condition vector (0 allowed: only the step embedding conditions).
        diffusion_step_embed_dim: width of the diffusion-step embedding (128 in DP3).
        down_dims: channel widths per U-Net level, e.g. (512, 1024, 2048); each divisible by ``n_groups``.
        kernel_size: temporal kernel of the Conv1d blocks (5 in DP3).
        n_groups: GroupNorm groups (8 in DP3).

    ``forward(sample, timestep, global_cond)``: sample (B, T, input_dim), timestep scalar / (B,) / (1,),
    global_cond (B, global_cond_dim) or None when ``global_cond_dim == 0``; returns (B, T, input_dim).
    """

    def __init__(
        self,
        input_dim: int,
        *,
        global_cond_dim: int,
        diffusion_step_embed_dim: int = 128,
        down_dims: Sequence[int] = (512, 1024, 2048),
        kernel_size: int = 5,
        n_groups: int = 8,
    ) -> None:
        super().__init__()
        down_dims = tuple(int(d) for d in down_dims)
        if input_dim < 1:
            raise ValueError(f"ConditionalUnet1D: input_dim must be >= 1, got {input_dim}")
        if global_cond_dim < 0:
            raise ValueError(f"ConditionalUnet1D: global_cond_dim must be >= 0, got {global_cond_dim}")
        if len(down_dims) < 1:
            raise ValueError("ConditionalUnet1D: down_dims must name at least one level")
        for d in down_dims:
            if d < n_groups or d % n_groups != 0:
                raise ValueError(f"ConditionalUnet1D: down_dims {down_dims} must all be multiples of n_groups {n_groups}")
        self.input_dim = input_dim
        self.global_cond_dim = global_cond_dim
        self.down_dims = down_dims
        #: Temporal length must be a multiple of this (one halving per level but the last).
        self.length_multiple = 2 ** (len(down_dims) - 1)

        dsed = diffusion_step_embed_dim
        self.diffusion_step_encoder = nn.Sequential(
            SinusoidalPosEmb(dsed),
            nn.Linear(dsed, dsed * 4),
            nn.Mish(),
            nn.Linear(dsed * 4, dsed),
        )
        cond_dim = dsed + global_cond_dim

        all_dims = (input_dim, *down_dims)
        in_out = list(zip(all_dims[:-1], all_dims[1:]))
        block_kw = dict(kernel_size=kernel_size, n_groups=n_groups)

        self.down_modules = nn.ModuleList()
        for ind, (dim_in, dim_out) in enumerate(in_out):
            is_last = ind >= len(in_out) - 1
            self.down_modules.append(
                nn.ModuleList(
                    [
                        ConditionalResidualBlock1D(dim_in, dim_out, cond_dim, **block_kw),
                        ConditionalResidualBlock1D(dim_out, dim_out, cond_dim, **block_kw),
                        Downsample1d(dim_out) if not is_last else nn.Identity(),
                    ]
                )
            )

        mid_dim = down_dims[-1]
        self.mid_modules = nn.ModuleList(
            [
                ConditionalResidualBlock1D(mid_dim, mid_dim, cond_dim, **block_kw),
                ConditionalResidualBlock1D(mid_dim, mid_dim, cond_dim, **block_kw),
            ]
        )

        self.up_modules = nn.ModuleList()
        for dim_in, dim_out in reversed(in_out[1:]):
            self.up_modules.append(
                nn.ModuleList(
                    [
                        ConditionalResidualBlock1D(dim_out * 2, dim_in, cond_dim, **block_kw),
                        ConditionalResidualBlock1D(dim_in, dim_in, cond_dim, **block_kw),
                        Upsample1d(dim_in),
                    ]
                )
            )

        start_dim = down_dims[0]
        self.final_conv = nn.Sequential(
            Conv1dBlock(start_dim, start_dim, kernel_size, n_groups=n_groups),
            nn.Conv1d(start_dim, input_dim, 1),
        )

    def residual_blocks(self) -> list[ConditionalResidualBlock1D]:
        """All FiLM residual blocks in execution order (down, mid, up)."""
        blocks: list[ConditionalResidualBlock1D] = []
        for res1, res2, _ in self.down_modules:
            blocks += [res1, res2]
        blocks += list(self.mid_modules)
        for res1, res2, _ in self.up_modules:
            blocks += [res1, res2]
        return blocks

    def _check_global_cond(self, global_cond: Tensor | None, batch: int) -> None:
        if self.global_cond_dim > 0:
            if global_cond is None:
                raise ValueError(f"ConditionalUnet1D: global_cond of shape (B, {self.global_cond_dim}) is required")
            if global_cond.shape != (batch, self.global_cond_dim):
                raise ValueError(
                    f"ConditionalUnet1D: global_cond must have shape ({batch}, {self.global_cond_dim}), "
                    f"got {tuple(global_cond.shape)}"
                )
        elif global_cond is not None and global_cond.numel() > 0:
            raise ValueError("ConditionalUnet1D: global_cond given but the network was built with global_cond_dim=0")

    def condition(self, timesteps: Tensor, global_cond: Tensor | None) -> Tensor:
        """FiLM input (N, diffusion_step_embed_dim + global_cond_dim): step embedding ++ global cond.

        timesteps (N,); global_cond (N, global_cond_dim) or None when global_cond_dim == 0.
        """
        cond = self.diffusion_step_encoder(timesteps)
        if self.global_cond_dim > 0 and global_cond is not None:
            cond = torch.cat([cond.to(global_cond.dtype), global_cond], dim=-1)
        return cond

    def precompute_film(self, timesteps: Tensor, global_cond: Tensor | None, *, batch: int | None = None) -> list[Tensor]:
        """FiLM parameters of every residual block for a whole sampling schedule, in one batched pass.

        During sampling the global condition is fixed and only the step changes, so the FiLM linears can be
        evaluated once for all S steps (reading their weights once instead of S times; exact same result).

        Args:
            timesteps: (S,) diffusion steps in the order they will be used.
            global_cond: (B, global_cond_dim), or None when global_cond_dim == 0 (then pass ``batch``).

        Returns: one tensor per block of :meth:`residual_blocks`, shape (S, B, 2, C_out, 1); pass
        ``[f[i] for f in film]`` as ``forward(..., film=...)`` for step i.
        """
        if timesteps.ndim != 1:
            raise ValueError(f"precompute_film: timesteps must have shape (S,), got {tuple(timesteps.shape)}")
        if global_cond is not None and global_cond.ndim == 2:
            batch = global_cond.shape[0]
        if batch is None:
            raise ValueError("precompute_film: batch is required when global_cond is None")
        self._check_global_cond(global_cond, batch)
        steps = timesteps.shape[0]
        step_cond = self.condition(timesteps, None)  # (S, dsed)
        cond = step_cond[:, None, :].expand(steps, batch, step_cond.shape[-1])
        if self.global_cond_dim > 0:
            assert global_cond is not None
            g = global_cond[None].expand(steps, batch, self.global_cond_dim)
            cond = torch.cat([cond.to(g.dtype), g], dim=-1)
        cond = cond.reshape(steps * batch, -1)
        return [blk.film(cond).reshape(steps, batch, 2, blk.out_channels, 1) for blk in self.residual_blocks()]

    def forward(
        self,
        sample: Tensor,
        timestep: Tensor | int | float,
        global_cond: Tensor | None = None,
        *,
        film: list[Tensor] | None = None,
    ) -> Tensor:
        """Denoise. sample (B, T, input_dim); timestep scalar, (1,) or (B,); global_cond (B, global_cond_dim).

        ``film``: optional precomputed FiLM parameters for this step (one (B, 2, C, 1) tensor per residual
        block, see :meth:`precompute_film`); when given, ``timestep`` and ``global_cond`` are not used.
        Returns (B, T, input_dim).
        """
        if sample.ndim != 3 or sample.shape[-1] != self.input_dim:
            raise ValueError(
                f"ConditionalUnet1D: sample must have shape (B, T, {self.input_dim}), got {tuple(sample.shape)}"
            )
        batch, length = sample.shape[0], sample.shape[1]
        if length % self.length_multiple != 0:
            raise ValueError(
                f"ConditionalUnet1D: sequence length {length} must be a multiple of {self.length_multiple} "
                f"for down_dims {self.down_dims}"
            )

        blocks = self.residual_blocks()
        if film is None:
            timesteps = torch.as_tensor(timestep, device=sample.device)
            if timesteps.ndim == 0:
                timesteps = timesteps[None]
            if timesteps.ndim != 1 or timesteps.shape[0] not in (1, batch):
                raise ValueError(
                    f"ConditionalUnet1D: timestep must be a scalar, (1,) or ({batch},), got {tuple(timesteps.shape)}"
                )
            self._check_global_cond(global_cond, batch)
            cond = self.condition(timesteps.expand(batch), global_cond).to(sample.dtype)
            film = [blk.film(cond) for blk in blocks]
        elif len(film) != len(blocks):
            raise ValueError(f"ConditionalUnet1D: film must hold {len(blocks)} tensors, got {len(film)}")

        x = sample.transpose(1, 2)  # (B, C, T)
        skips: list[Tensor] = []
        k = 0
        for res1, res2, down in self.down_modules:
            x = res1(x, film=film[k])
            x = res2(x, film=film[k + 1])
            k += 2
            skips.append(x)
            x = down(x)
        for mid in self.mid_modules:
            x = mid(x, film=film[k])
            k += 1
        for res1, res2, up in self.up_modules:
            x = torch.cat((x, skips.pop()), dim=1)
            x = res1(x, film=film[k])
            x = res2(x, film=film[k + 1])
            k += 2
            x = up(x)
        x = self.final_conv(x)
        return x.transpose(1, 2)
