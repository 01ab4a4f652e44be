"""TopicFM feature pyramid (FPN) backbone: a gray image in, 1/8 (coarse) and 1/2 (fine) maps out.

Module and parameter names follow the authors' released checkpoints (``backbone.layer0.conv``,
``backbone.layer3_outconv2.0.norm``, ``backbone.norm_outlayer3``, ...), so their state dicts load
directly.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class ChannelLayerNorm(nn.Module):
    """LayerNorm over the channel axis of an (N, C, H, W) map (ConvNeXt 'channels_first' style).

    Written out (mean, biased variance, eps=1e-6 inside the square root) exactly as the authors do,
    rather than with F.layer_norm on a permuted tensor, so the outputs match theirs bit for bit.
    """

    def __init__(self, channels: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(channels))
        self.bias = nn.Parameter(torch.zeros(channels))
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Normalise each pixel's channel vector, then scale and shift per channel."""
        mean = x.mean(1, keepdim=True)
        var = (x - mean).pow(2).mean(1, keepdim=True)
        x = (x - mean) / torch.sqrt(var + self.eps)
        return self.weight[:, None, None] * x + self.bias[:, None, None]


class ConvBlock(nn.Module):
    """Conv (no bias) -> BatchNorm (eps 1e-6, the authors' value) -> GELU."""

    def __init__(self, in_dim: int, out_dim: int, kernel_size: int = 3, stride: int = 1) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_dim, out_dim, kernel_size, stride=stride, padding=kernel_size // 2, bias=False)
        self.norm = nn.BatchNorm2d(out_dim, eps=1e-6)
        self.act = nn.GELU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Apply conv, norm and activation."""
        return self.act(self.norm(self.conv(x)))


def _stage(in_dim: int, out_dim: int, stride: int) -> nn.Sequential:
    """Two ConvBlocks, the first one strided: one resolution level of the bottom-up path."""
    return nn.Sequential(ConvBlock(in_dim, out_dim, stride=stride), ConvBlock(out_dim, out_dim))


def _merge_head(in_dim: int, out_dim: int) -> nn.Sequential:
    """ConvBlock then a plain 3x3 conv: fuses a lateral map with the upsampled coarser level."""
    return nn.Sequential(ConvBlock(in_dim, out_dim), nn.Conv2d(out_dim, out_dim, 3, padding=1, bias=False))


def _up2(x: torch.Tensor) -> torch.Tensor:
    """Bilinear x2 upsampling with align_corners=True, as in the authors' FPN."""
    return F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=True)


class FPN(nn.Module):
    """Bottom-up path at 1/2, 1/2, 1/4, 1/8, 1/16, then a top-down path back to 1/8 and 1/2.

    Returns (coarse, fine): a ``block_dims[2]``-channel map at 1/8 and a ``block_dims[0]``-channel
    map at 1/2 of the input resolution, each channel-LayerNormed. Input sides must be divisible by 16.
    """

    def __init__(self, initial_dim: int, block_dims: list[int]) -> None:
        super().__init__()
        d0, d1, d2, d3 = block_dims
        self.layer0 = ConvBlock(1, initial_dim, kernel_size=7, stride=2)  # 1/2
        self.layer1 = _stage(initial_dim, d0, stride=1)  # 1/2
        self.layer2 = _stage(d0, d1, stride=2)  # 1/4
        self.layer3 = _stage(d1, d2, stride=2)  # 1/8
        self.layer4 = _stage(d2, d3, stride=2)  # 1/16
        # Lateral 1x1 convs lift the finer map to the coarser level's width before the sum.
        self.layer3_outconv = nn.Conv2d(d2, d3, 1, bias=False)
        self.layer3_outconv2 = _merge_head(d3, d2)
        self.norm_outlayer3 = ChannelLayerNorm(d2)
        self.layer2_outconv = nn.Conv2d(d1, d2, 1, bias=False)
        self.layer2_outconv2 = _merge_head(d2, d1)
        self.layer1_outconv = nn.Conv2d(d0, d1, 1, bias=False)
        self.layer1_outconv2 = _merge_head(d1, d0)
        self.norm_outlayer1 = ChannelLayerNorm(d0)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Compute the (1/8, 1/2) feature maps of a (N, 1, H, W) image batch."""
        x1 = self.layer1(self.layer0(x))
        x2 = self.layer2(x1)
        x3 = self.layer3(x2)
        x4 = self.layer4(x3)
        x3_out = self.layer3_outconv2(self.layer3_outconv(x3) + _up2(x4))
        x2_out = self.layer2_outconv2(self.layer2_outconv(x2) + _up2(x3_out))
        x1_out = self.layer1_outconv2(self.layer1_outconv(x1) + _up2(x2_out))
        return self.norm_outlayer3(x3_out), self.norm_outlayer1(x1_out)
