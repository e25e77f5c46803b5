"""The paper's actor–critic network (appendix, "Policy network structure" table).

Actor and critic are two separate networks of identical structure, no shared parameters:

- voxel branch: Conv3d 3→16→32→64, kernel 3, stride 2, padding 1, each followed by
  BatchNorm3d and ReLU (51 × 55 × 30 → 26 × 28 × 15 → 13 × 14 × 8 → 7 × 7 × 4), adaptive average
  pooling to 2 × 2 × 2, flatten (512), Linear 512→256→128 with ELU;
- proprioception branch: Linear 21→128→64 with ELU;
- fusion: concatenate (128 + 64 = 192), Linear 192→256→128 with ELU;
- head: actor Linear 128→6 (Gaussian mean), critic Linear 128→1 (value).

The actor's Gaussian has a state-independent standard deviation: one learned scalar shared by
the six action dimensions ("state-independent scalar standard deviation initialised to 1.0"),
stored as ``log_std`` = 0. BatchNorm only in the voxel encoder; no observation normalisation.

Pooling is :class:`AdaptiveAvgPool3dExplicit`: the bins of ``nn.AdaptiveAvgPool3d`` (start
``floor(i·L/n)``, end ``ceil((i+1)·L/n)``) written out — as one average pool where the bins are
uniform (7 × 7 × 4 → 2 × 2 × 2: kernel (4, 4, 2), stride (3, 3, 2)), else as slices and means —
because torch's ONNX exporter cannot export adaptive pooling whose input size is not a multiple
of the output size. ``tests/test_network_export.py`` proves it equal to the torch op.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from oralscan.drivers.config import param

__all__ = ["NetworkConfig", "AdaptiveAvgPool3dExplicit", "VoxelProprioNet", "Actor", "Critic", "ActorCritic"]


@dataclass(frozen=True)
class NetworkConfig:
    """Network sizes (defaults: the paper's table)."""

    in_channels: int = param(3, lo=1, hi=3, doc="memory channels: 3 tri-state one-hot, 1 binary occupancy (ablation)")
    grid_shape: tuple[int, int, int] = param((51, 55, 30), lo=8, hi=512, doc="memory grid (x, y, z) voxels")
    proprio_dim: int = param(21, lo=1, hi=256, doc="proprioception length")
    action_dim: int = param(6, lo=1, hi=16, doc="action length")
    conv_channels: tuple[int, int, int] = param((16, 32, 64), lo=1, hi=1024, doc="Conv3d output channels")
    pool_size: int = param(2, lo=1, hi=8, doc="adaptive average pooling output per axis")
    voxel_mlp: tuple[int, int] = param((256, 128), lo=1, hi=4096, doc="voxel post-MLP widths")
    proprio_mlp: tuple[int, int] = param((128, 64), lo=1, hi=4096, doc="proprioception MLP widths")
    fusion_mlp: tuple[int, int] = param((256, 128), lo=1, hi=4096, doc="fusion MLP widths")
    init_std: float = param(1.0, lo=1e-3, hi=10.0, doc="initial action standard deviation")


class AdaptiveAvgPool3dExplicit(nn.Module):
    """``nn.AdaptiveAvgPool3d(out)`` as explicit bins (exportable to ONNX for any input size).

    Bin i of an axis of length L spans [floor(i·L/out), ceil((i+1)·L/out)). When every axis's
    bins have one length and one spacing (always so for out = 2: kernel ceil(L/2), stride
    floor(L/2)), that is a plain average pool (one ONNX AveragePool); otherwise each bin is a
    slice and a mean.

    Input (N, C, D, H, W) → output (N, C, out, out, out).
    """

    def __init__(self, out: int) -> None:
        super().__init__()
        self.out = out

    @staticmethod
    def bins(length: int, out: int) -> list[tuple[int, int]]:
        """[(start, end)] of the ``out`` bins over ``length`` (adaptive pooling's edges)."""
        return [(math.floor(i * length / out), math.ceil((i + 1) * length / out)) for i in range(out)]

    @staticmethod
    def _uniform(bins: list[tuple[int, int]]) -> tuple[int, int] | None:
        """(kernel, stride) if the bins are equally long and equally spaced, else None."""
        kernel = {e - s for s, e in bins}
        stride = {b[0] - a[0] for a, b in zip(bins[:-1], bins[1:])} or {1}
        return (kernel.pop(), stride.pop()) if len(kernel) == 1 and len(stride) == 1 else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        sizes = [int(s) for s in x.shape[-3:]]
        axes = [self.bins(n, self.out) for n in sizes]
        uniform = [self._uniform(b) for b in axes]
        if all(u is not None for u in uniform):
            return nn.functional.avg_pool3d(x, kernel_size=tuple(u[0] for u in uniform),
                                            stride=tuple(u[1] for u in uniform))
        planes = []
        for d0, d1 in axes[0]:
            rows = []
            for h0, h1 in axes[1]:
                cols = [x[..., d0:d1, h0:h1, w0:w1].mean(dim=(-3, -2, -1)) for w0, w1 in axes[2]]
                rows.append(torch.stack(cols, dim=-1))
            planes.append(torch.stack(rows, dim=-2))
        return torch.stack(planes, dim=-3)


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(a, b), nn.ELU()]
    return nn.Sequential(*layers)


class VoxelProprioNet(nn.Module):
    """Voxel branch + proprioception branch + fusion → ``out_dim`` (no activation on the head)."""

    def __init__(self, cfg: NetworkConfig, out_dim: int) -> None:
        super().__init__()
        convs: list[nn.Module] = []
        c_in = cfg.in_channels
        for c_out in cfg.conv_channels:
            convs += [nn.Conv3d(c_in, c_out, kernel_size=3, stride=2, padding=1),
                      nn.BatchNorm3d(c_out), nn.ReLU()]
            c_in = c_out
        self.voxel_encoder = nn.Sequential(*convs)
        self.pool = AdaptiveAvgPool3dExplicit(cfg.pool_size)
        self.voxel_mlp = _mlp([c_in * cfg.pool_size ** 3, *cfg.voxel_mlp])
        self.proprio_mlp = _mlp([cfg.proprio_dim, *cfg.proprio_mlp])
        self.fusion = _mlp([cfg.voxel_mlp[-1] + cfg.proprio_mlp[-1], *cfg.fusion_mlp])
        self.head = nn.Linear(cfg.fusion_mlp[-1], out_dim)

    def forward(self, memory: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        """memory (N, C, 51, 55, 30), proprio (N, 21) → (N, out_dim)."""
        v = self.pool(self.voxel_encoder(memory)).flatten(1)
        z = torch.cat([self.voxel_mlp(v), self.proprio_mlp(proprio)], dim=1)
        return self.head(self.fusion(z))


class Actor(nn.Module):
    """Gaussian policy: mean from the network, one state-independent log-std."""

    def __init__(self, cfg: NetworkConfig = NetworkConfig()) -> None:
        super().__init__()
        self.cfg = cfg
        self.net = VoxelProprioNet(cfg, cfg.action_dim)
        self.log_std = nn.Parameter(torch.tensor(math.log(cfg.init_std)))

    def forward(self, memory: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        """The deterministic action: the Gaussian mean (N, 6), unscaled."""
        return self.net(memory, proprio)

    def distribution(self, memory: torch.Tensor, proprio: torch.Tensor) -> torch.distributions.Normal:
        """The action distribution N(mean, std²·I)."""
        mean = self.net(memory, proprio)
        return torch.distributions.Normal(mean, self.log_std.exp().expand_as(mean))


class Critic(nn.Module):
    """State value."""

    def __init__(self, cfg: NetworkConfig = NetworkConfig()) -> None:
        super().__init__()
        self.cfg = cfg
        self.net = VoxelProprioNet(cfg, 1)

    def forward(self, memory: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        """(N,) value."""
        return self.net(memory, proprio).squeeze(-1)


class ActorCritic(nn.Module):
    """The two networks side by side (separate parameters)."""

    def __init__(self, cfg: NetworkConfig = NetworkConfig()) -> None:
        super().__init__()
        self.cfg = cfg
        self.actor = Actor(cfg)
        self.critic = Critic(cfg)
