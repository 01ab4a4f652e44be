"""TopicFM feature pyramid (FPN) backbone: a gray image in, 1/8 (coarse) and 1/2 (fine) maps out.

Module and parameter names follow the authors' released checkpoints (``backbone.layer0.conv``,
``backbone.layer3_outconv2.0.norm``, ``backbone.norm_outlayer3``, ...), so their state dicts load
directly.

Inference speed-ups, none of which changes the state dict (loading stays strict, keys unchanged):

* :meth:`FPN.fuse` folds each eval-mode BatchNorm into the convolution before it (weights in
  float64, then rounded once: equal to conv -> BN up to float32 rounding); the folded weights are
  non-persistent buffers, dropped again when a state dict is loaded;
* a folded block runs as ONE oneDNN convolution with the GELU as its post-op
  (``torch.ops.mkldnn._convolution_pointwise``, what torch.compile emits on CPU) instead of a
  convolution and a separate pass over its output; where that op is missing (another build, a GPU)
  the plain convolution and GELU run instead;
* :meth:`FPN.set_channels_last` keeps every map in channels_last (NHWC) memory, the layout the
  oneDNN convolutions run fastest in (and the one bf16/AMX kernels expect);
* :meth:`FPN.encode` computes only what the coarse stage needs (bottom-up path and the 1/8 top-down
  level); the 1/2 fine map, about half the backbone's work, is computed afterwards, either in full
  (:meth:`FPN.decode_fine`) or only on the tiles that hold the windows of the coarse matches
  (:meth:`FPN.fine_windows`), so its cost follows the matches.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from pipeline.infra import hardware

_CONV_GELU = getattr(torch.ops.mkldnn, "_convolution_pointwise", None) if torch.backends.mkldnn.is_available() else None


def conv_gelu(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, stride: tuple[int, int],
              padding: tuple[int, int]) -> torch.Tensor:
    """GELU(conv2d(x, weight, bias)) (exact erf GELU), fused into one oneDNN call on CPU when possible.

    Follows a CPU autocast the way F.conv2d does (input, weight and bias in the autocast dtype).
    The plain path runs instead where the fused op does not apply: no such op in this build, not
    on CPU, dtypes other than float32 / bfloat16, a dtype oneDNN refuses on this CPU (bf16 without
    AVX-512 BW/VL/DQ or AVX-NE-CONVERT: :func:`pipeline.infra.hardware.fused_conv_gelu_runs`), or gradients
    needed (the op has no backward).
    """
    dtype = torch.get_autocast_dtype("cpu") if torch.is_autocast_enabled("cpu") else x.dtype
    if (_CONV_GELU is None or x.device.type != "cpu" or not torch.backends.mkldnn.enabled
            or dtype not in (torch.float32, torch.bfloat16) or not hardware.fused_conv_gelu_runs(dtype)
            or (torch.is_grad_enabled() and (x.requires_grad or weight.requires_grad))):
        return F.gelu(F.conv2d(x, weight, bias, stride, padding))
    x, weight = x.to(dtype), weight.to(dtype)
    bias = None if bias is None else bias.to(dtype)
    return _CONV_GELU(x, weight, bias, list(padding), list(stride), [1, 1], 1, "gelu", [], "none")


# Tiles of the on-demand fine map: FINE_TILE x FINE_TILE pixels of the 1/2 map (8 x 8 coarse cells).
FINE_TILE = 32
TILES_PER_BATCH = 16  # tiles computed together (bounds the temporary memory)


class ChannelLayerNorm(nn.Module):
    """LayerNorm over the channel axis of an (N, C, H, W) map (ConvNeXt 'channels_first' style).

    On (N, C, H, W)-contiguous maps it is written out (mean, biased variance, eps=1e-6 inside the
    square root) exactly as the authors do, so the outputs match theirs bit for bit. On
    channels_last maps (the prepared model) the channel vectors are contiguous and one fused
    F.layer_norm over them does the same to float rounding (statistics in float32 also for bf16
    input, the output in the input's precision), about five passes over the map fewer.
    """

    def __init__(self, channels: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(channels))
        self.bias = nn.Parameter(torch.zeros(channels))
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Normalise each pixel's channel vector, then scale and shift per channel."""
        if x.shape[1] > 1 and not x.is_contiguous() and x.is_contiguous(memory_format=torch.channels_last):
            nhwc = F.layer_norm(x.permute(0, 2, 3, 1), (x.shape[1],), self.weight, self.bias, self.eps)
            return nhwc.permute(0, 3, 1, 2)
        x = x.float()
        mean = x.mean(1, keepdim=True)
        var = (x - mean).pow(2).mean(1, keepdim=True)
        x = (x - mean) / torch.sqrt(var + self.eps)
        return self.weight[:, None, None] * x + self.bias[:, None, None]


class ConvBlock(nn.Module):
    """Conv (no bias) -> BatchNorm (eps 1e-6, the authors' value) -> GELU; BN foldable into the conv."""

    def __init__(self, in_dim: int, out_dim: int, kernel_size: int = 3, stride: int = 1) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_dim, out_dim, kernel_size, stride=stride, padding=kernel_size // 2, bias=False)
        self.norm = nn.BatchNorm2d(out_dim, eps=1e-6)
        self.act = nn.GELU()
        # Folded conv + BN (see fuse); not part of the state dict.
        self.register_buffer("fused_weight", None, persistent=False)
        self.register_buffer("fused_bias", None, persistent=False)

    @property
    def fused(self) -> bool:
        """Whether the BatchNorm is folded into the convolution."""
        return self.fused_weight is not None

    @torch.no_grad()
    def fuse(self) -> None:
        """Fold the eval-mode BatchNorm: w' = w * g / sqrt(var + eps), b' = beta - mean * g / sqrt(var + eps)."""
        if self.training:
            raise RuntimeError("BatchNorm can only be folded in eval mode (running statistics)")
        n = self.norm
        scale = n.weight.double() / torch.sqrt(n.running_var.double() + n.eps)
        weight = self.conv.weight.double() * scale[:, None, None, None]
        channels_last = not self.conv.weight.is_contiguous()  # set_channels_last ran before fuse
        fmt = torch.channels_last if channels_last else torch.contiguous_format
        self.fused_weight = weight.to(self.conv.weight.dtype).contiguous(memory_format=fmt)
        self.fused_bias = (n.bias.double() - n.running_mean.double() * scale).to(self.conv.weight.dtype)

    def unfuse(self) -> None:
        """Go back to the separate conv and BatchNorm."""
        self.fused_weight = None
        self.fused_bias = None

    def _load_from_state_dict(self, *args, **kwargs) -> None:  # type: ignore[no-untyped-def]
        """New weights invalidate the folded ones: drop them (call fuse again)."""
        self.unfuse()
        super()._load_from_state_dict(*args, **kwargs)

    def forward(self, x: torch.Tensor, padding: int | None = None) -> torch.Tensor:
        """Apply conv, norm and activation; ``padding`` overrides the conv's (0: 'valid', for tiles)."""
        pad = self.conv.padding if padding is None else (padding, padding)
        if self.fused:
            return conv_gelu(x, self.fused_weight, self.fused_bias, self.conv.stride, pad)
        return self.act(self.norm(F.conv2d(x, self.conv.weight, None, self.conv.stride, pad)))


def _stage(in_dim: int, out_dim: int, stride: int) -> nn.Sequential:
    """Two ConvBlocks, the first one strided: one resolution level of the bottom-up path."""
    return nn.Sequential(ConvBlock(in_dim, out_dim, stride=stride), ConvBlock(out_dim, out_dim))


def _merge_head(in_dim: int, out_dim: int) -> nn.Sequential:
    """ConvBlock then a plain 3x3 conv: fuses a lateral map with the upsampled coarser level."""
    return nn.Sequential(ConvBlock(in_dim, out_dim), nn.Conv2d(out_dim, out_dim, 3, padding=1, bias=False))


def _up2(x: torch.Tensor) -> torch.Tensor:
    """Bilinear x2 upsampling with align_corners=True, as in the authors' FPN."""
    return F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=True)


def _bilinear_taps(pos: torch.Tensor, in_size: int, out_size: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Source indices (i0, i1) and weight of i1 of output positions ``pos`` (in range) of an
    align_corners=True bilinear resize from ``in_size`` to ``out_size``, in PyTorch's float32 arithmetic."""
    scale = torch.tensor(float(in_size - 1), dtype=torch.float32) / (out_size - 1)
    src = scale * pos.to(torch.float32)
    i0 = src.floor().long().clamp(max=in_size - 1)
    lam = (src - i0).clamp(0.0, 1.0)
    i1 = i0 + (i0 < in_size - 1).long()
    return i0, i1, lam


def _crop_batch(x: torch.Tensor, y0: list[int], x0: list[int], h: int, w: int) -> torch.Tensor:
    """Windows (N, C, h, w) (channels_last) of a (1, C, H, W) map at top-left corners (y0, x0), zero off the map."""
    _, c, height, width = x.shape
    out = torch.empty((len(y0), c, h, w), dtype=x.dtype, device=x.device, memory_format=torch.channels_last)
    for i, (ty, tx) in enumerate(zip(y0, x0)):
        ya, yb, xa, xb = max(ty, 0), min(ty + h, height), max(tx, 0), min(tx + w, width)
        if (ya, yb, xa, xb) != (ty, ty + h, tx, tx + w):
            out[i].zero_()
        out[i, :, ya - ty : yb - ty, xa - tx : xb - tx] = x[0, :, ya:yb, xa:xb]
    return out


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
        self.memory_format = torch.contiguous_format

    def fuse(self) -> FPN:
        """Fold every BatchNorm into its convolution (eval mode); returns self."""
        for module in self.modules():
            if isinstance(module, ConvBlock):
                module.fuse()
        return self

    def set_channels_last(self) -> FPN:
        """Run in channels_last (NHWC) memory: weights converted now, inputs at each call; returns self."""
        self.memory_format = torch.channels_last
        return self.to(memory_format=self.memory_format)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Compute the (1/8, 1/2) feature maps of a (N, 1, H, W) image batch."""
        coarse, pyramid = self.encode(x)
        return coarse, self.decode_fine(pyramid)

    def encode(self, x: torch.Tensor) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """The 1/8 map and the pyramid (x1 at 1/2, x2 at 1/4, un-normalised 1/8 output) the fine map needs."""
        x = x.contiguous(memory_format=self.memory_format)
        x1 = self.layer1(self.layer0(x))
        x2 = self.layer2(x1)
        x3 = self.layer3(x2)
        x4 = self.layer4(x3)
        x3_out = self.layer3_outconv2(self.layer3_outconv(x3) + _up2(x4))
        return self.norm_outlayer3(x3_out), (x1, x2, x3_out)

    def decode_fine(self, pyramid: tuple[torch.Tensor, torch.Tensor, torch.Tensor]) -> torch.Tensor:
        """The whole 1/2 fine map from :meth:`encode`'s pyramid."""
        x1, x2, x3_out = pyramid
        x2_out = self.layer2_outconv2(self.layer2_outconv(x2) + _up2(x3_out))
        x1_out = self.layer1_outconv2(self.layer1_outconv(x1) + _up2(x2_out))
        return self.norm_outlayer1(x1_out)

    @staticmethod
    def window_tiles(ids: torch.Tensor, coarse_w: int, fine_hw: tuple[int, int], stride: int, window: int) -> torch.Tensor:
        """Boolean (tiles_y, tiles_x) map of the FINE_TILE tiles of the fine map that the W x W windows
        centred on coarse cells ``ids`` touch (pixels outside the map excluded: they read as zero)."""
        hf, wf = fine_hw
        need = torch.zeros(-(-hf // FINE_TILE), -(-wf // FINE_TILE), dtype=torch.bool, device=ids.device)
        if ids.numel() == 0:
            return need
        r = window // 2
        cy, cx = torch.div(ids, coarse_w, rounding_mode="floor") * stride, (ids % coarse_w) * stride
        y0, y1 = (cy - r).clamp(0, hf - 1) // FINE_TILE, (cy + r).clamp(0, hf - 1) // FINE_TILE
        x0, x1 = (cx - r).clamp(0, wf - 1) // FINE_TILE, (cx + r).clamp(0, wf - 1) // FINE_TILE
        for ys in (y0, y1):  # a window is smaller than a tile: at most 2 x 2 tiles
            for xs in (x0, x1):
                need[ys, xs] = True
        return need

    @staticmethod
    def _axis_plan(starts: torch.Tensor, n_half: int, n_quarter: int) -> dict:
        """Per tile start (K,) along one axis, where each top-down level of a fine tile reads.

        A tile's FINE_TILE outputs need s1 = lateral(x1) + up(x2_out) on FINE_TILE + 4 positions
        (two 'valid' 3x3 convs) from ``p1``; up(x2_out) there is the (K, FINE_TILE + 4, n2) matrix
        ``up`` (bilinear, align_corners=True, PyTorch's taps and weights; zero rows off the map)
        times x2_out on n2 positions from ``q``, which need s2 on n2 + 4 positions from q - 2.
        ``ok1``/``ok2``: which of those positions lie on the map (elsewhere the zero padding).
        """
        dev = starts.device
        p1 = starts[:, None] - 2 + torch.arange(FINE_TILE + 4, device=dev)
        ok1 = (p1 >= 0) & (p1 < n_half)
        a0, a1, lam = _bilinear_taps(p1.clamp(0, n_half - 1), n_quarter, n_half)
        q = a0.amin(dim=1, keepdim=True)
        n2 = int((a1 - q).max()) + 1
        up = torch.zeros(*p1.shape, n2, device=dev)
        up.scatter_add_(2, (a0 - q)[..., None], ((1 - lam) * ok1)[..., None])
        up.scatter_add_(2, (a1 - q)[..., None], (lam * ok1)[..., None])
        p2 = q - 2 + torch.arange(n2 + 4, device=dev)
        ok2 = (p2 >= 0) & (p2 < n_quarter)
        return {"p1": p1[:, 0].tolist(), "ok1": ok1, "up": up, "p2": p2[:, 0].tolist(), "ok2": ok2, "n2": n2}

    def _fine_tiles(self, x1: torch.Tensor, s2: torch.Tensor, ty: list[int], tx: list[int], py: dict, px: dict) -> torch.Tensor:
        """Fine-map tiles (N, FINE_TILE, FINE_TILE, C0) at tile rows ``ty``, columns ``tx``; zero off the map."""
        ok2 = py["ok2"][ty][:, None, :, None] & px["ok2"][tx][:, None, None, :]
        ok1 = py["ok1"][ty][:, None, :, None] & px["ok1"][tx][:, None, None, :]
        border = not bool(ok2.all() and ok1.all())

        def head_valid(head: nn.Sequential, s: torch.Tensor, ok: torch.Tensor) -> torch.Tensor:
            y = head[0](s, padding=0)
            if border:  # the second conv's zero padding
                y = y * ok[:, :, 1:-1, 1:-1].to(y.dtype)
            return F.conv2d(y, head[1].weight, None, 1, 0)

        # Level 1/4: x2_out on each tile's n2 x n2 region.
        n2y, n2x = py["n2"], px["n2"]
        s2_tiles = _crop_batch(s2, [py["p2"][i] for i in ty], [px["p2"][i] for i in tx], n2y + 4, n2x + 4)
        x2_out = head_valid(self.layer2_outconv2, s2_tiles, ok2)
        # Level 1/2: s1 = lateral(x1) + up(x2_out), the upsampling as two small matrix products.
        size = FINE_TILE + 4
        lateral = self.layer1_outconv(_crop_batch(x1, [py["p1"][i] for i in ty], [px["p1"][i] for i in tx], size, size))
        with torch.autocast(x1.device.type, enabled=False):
            up = torch.einsum("nhy,nyxc->nhxc", py["up"][ty], x2_out.permute(0, 2, 3, 1).float())
            up = torch.einsum("nwx,nhxc->nhwc", px["up"][tx], up)
        s1 = lateral + up.to(lateral.dtype).permute(0, 3, 1, 2)
        fine = self.norm_outlayer1(head_valid(self.layer1_outconv2, s1, ok1))
        if border:
            fine = fine * ok1[:, :, 2:-2, 2:-2]
        return fine.permute(0, 2, 3, 1)

    def fine_map_tiles(self, pyramid: tuple, need: torch.Tensor, pad: int) -> torch.Tensor:
        """The fine map (H + 2 pad, W + 2 pad, C0), channels last, computed only on the ``need`` tiles.

        Equal to :meth:`decode_fine` (zero-framed) to float rounding on those tiles; the frame of
        ``pad`` pixels around the map is zero; other tiles are left uninitialised (never read by
        the windows the tiles were chosen for). The 1/4-level input s2 = lateral(x2) + up(x3_out)
        is formed in full (a 1x1 conv and an upsampling: a few per cent of the fine map's cost).
        """
        x1, x2, x3_out = pyramid
        hf, wf = x1.shape[2:]
        nty, ntx = need.shape
        channels = self.norm_outlayer1.weight.shape[0]
        dev = x1.device
        s2 = self.layer2_outconv(x2) + _up2(x3_out)
        buf = torch.empty(nty * FINE_TILE + 2 * pad, ntx * FINE_TILE + 2 * pad, channels, device=dev)
        buf[:pad].zero_()
        buf[:, :pad].zero_()
        buf[pad + hf :].zero_()
        buf[:, pad + wf :].zero_()
        tiles = buf[pad : pad + nty * FINE_TILE, pad : pad + ntx * FINE_TILE].view(nty, FINE_TILE, ntx, FINE_TILE, channels)
        py = self._axis_plan(torch.arange(nty, device=dev) * FINE_TILE, hf, x2.shape[2])
        px = self._axis_plan(torch.arange(ntx, device=dev) * FINE_TILE, wf, x2.shape[3])
        ty, tx = need.nonzero(as_tuple=True)
        # Interior tiles first: batches without a map edge skip the padding masks.
        edge = (ty == 0) | (ty >= nty - 2) | (tx == 0) | (tx >= ntx - 2)
        order = torch.argsort(edge.to(torch.uint8), stable=True)
        ty, tx = ty[order].tolist(), tx[order].tolist()
        for start in range(0, len(ty), TILES_PER_BATCH):
            by, bx = ty[start : start + TILES_PER_BATCH], tx[start : start + TILES_PER_BATCH]
            tiles[by, :, bx] = self._fine_tiles(x1, s2, by, bx, py, px).float()
        return buf
