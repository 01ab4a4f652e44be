"""Dynamic fine refinement: MLP-Mixer on window pairs, a self-detector on image 0, expectations.

Paper Sec. "Dynamic Feature Refinement":
* two MLP-Mixer blocks transform the concatenated (2 * W*W, C) tokens of the two windows;
* the detector D (one MLP-Mixer block on window 0 + a linear layer) gives a score map S^A; the
  heatmap H^A = softmax(S^A / t) with the authors' inference temperature t = 0.1;
* Eq. fine_kpts_estimation: x_hat = sum_n H^A_n G_n, f_hat^A = sum_n H^A_n P^A_n, where G is the
  window grid in normalised coordinates [-1, 1] (x first);
* H^B = softmax(<f_hat^A, P^B> / sqrt(C)) (the authors scale by 1/sqrt(C); the paper omits it),
  y_hat = sum_n H^B_n G_n; the fine confidence max_n H^B_n is multiplied by the coarse one.
Offsets go from normalised window units to pixels as offset * (W // 2) * (image / fine-map scale).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

DETECTOR_TEMPERATURE = 0.1


class MLPMixerBlock(nn.Module):
    """Token mixing over the n_tokens axis, then channel mixing; LayerNorm after each, residuals."""

    def __init__(self, n_tokens: int, channels: int) -> None:
        super().__init__()
        self.mlp1 = nn.Sequential(nn.Linear(n_tokens, n_tokens), nn.GELU(), nn.Linear(n_tokens, n_tokens))
        self.mlp2 = nn.Sequential(nn.Linear(channels, channels), nn.GELU(), nn.Linear(channels, channels))
        self.norm1 = nn.LayerNorm(channels)
        self.norm2 = nn.LayerNorm(channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Mix an (M, n_tokens, C) tensor."""
        x = x + self.norm1(self.mlp1(x.transpose(1, 2)).transpose(1, 2))
        return x + self.norm2(self.mlp2(x))


class FineNetwork(nn.Module):
    """MLP-Mixer encoder over both windows plus the score-map detector for window 0."""

    def __init__(self, d_model: int, n_feats: int, n_blocks: int) -> None:
        super().__init__()
        self.encoder_layers = nn.ModuleList(MLPMixerBlock(2 * n_feats, d_model) for _ in range(n_blocks))
        self.detector = nn.Sequential(MLPMixerBlock(n_feats, d_model), nn.Linear(d_model, 1))
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)

    def forward(self, win0: torch.Tensor, win1: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Encode (M, WW, C) windows; return the encoded windows and window 0's score map (M, WW)."""
        feat = torch.cat((win0, win1), dim=1)
        for layer in self.encoder_layers:
            feat = layer(feat)
        win0, win1 = feat[:, : win0.shape[1]], feat[:, win0.shape[1] :]
        return win0, win1, self.detector(win0).squeeze(-1)


def _window_coords(ids: torch.Tensor, coarse_w: int, stride: int, window: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Fine-map rows and columns (M, W, 1), (M, 1, W) of the W x W windows centred on coarse cells ``ids``."""
    r = window // 2
    cx, cy = ids % coarse_w, torch.div(ids, coarse_w, rounding_mode="floor")
    offsets = torch.arange(window, device=ids.device) - r
    ys = (cy * stride)[:, None, None] + offsets[None, :, None]
    xs = (cx * stride)[:, None, None] + offsets[None, None, :]
    return ys, xs


def crop_windows(feat: torch.Tensor, ids: torch.Tensor, coarse_w: int, stride: int, window: int) -> torch.Tensor:
    """W x W fine-map windows centred on coarse cells ``ids``; (M, W*W, C), row-major inside a window.

    Equal to the authors' ``F.unfold(feat, W, stride=stride, padding=W // 2)[..., ids]`` (pixels off
    the map are zero) but only for the selected cells: a gather of M * W * W channel vectors, no
    padded copy of the map. ``feat``: (C, Hf, Wf) fine map of one image (any memory format).
    """
    c, h, w = feat.shape
    ys, xs = _window_coords(ids, coarse_w, stride, window)
    inside = ((ys >= 0) & (ys < h) & (xs >= 0) & (xs < w))[..., None]
    win = feat.permute(1, 2, 0)[ys.clamp(0, h - 1), xs.clamp(0, w - 1)]  # (M, W, W, C)
    win = win * inside.to(win.dtype)
    return win.reshape(ids.shape[0], window * window, c)


def windows_from_padded(padded: torch.Tensor, ids: torch.Tensor, coarse_w: int, stride: int, window: int, pad: int) -> torch.Tensor:
    """:func:`crop_windows` from a zero-framed (Hf + 2 pad, Wf + 2 pad, C) channels-last map (pad >= W // 2)."""
    ys, xs = _window_coords(ids, coarse_w, stride, window)
    win = padded[ys + pad, xs + pad]
    return win.reshape(ids.shape[0], window * window, padded.shape[-1])


def window_grid(window: int, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """(W*W, 2) window grid (x, y) in normalised coordinates, linspace(-1, 1, W) along each axis."""
    lin = torch.linspace(-1.0, 1.0, window, device=device, dtype=dtype)
    gy, gx = torch.meshgrid(lin, lin, indexing="ij")
    return torch.stack([gx.flatten(), gy.flatten()], dim=1)


def refine(
    win0: torch.Tensor, win1: torch.Tensor, score0: torch.Tensor, window: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Normalised sub-window offsets (M, 2) for both images and the fine confidence (M,)."""
    grid = window_grid(window, win0.device, win0.dtype)
    heat0 = F.softmax(score0 / DETECTOR_TEMPERATURE, dim=-1)
    offset0 = heat0 @ grid
    desc0 = torch.einsum("mn,mnc->mc", heat0, win0)
    sim = torch.einsum("mc,mnc->mn", desc0, win1) / win0.shape[-1] ** 0.5
    heat1 = F.softmax(sim, dim=-1)
    offset1 = heat1 @ grid
    return offset0, offset1, heat1.max(dim=-1).values
