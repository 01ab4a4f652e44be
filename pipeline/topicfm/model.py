"""The TopicFM network (TopicFM-fast and TopicFM+): two gray images in, coarse and refined matches out."""

from __future__ import annotations

import contextlib
import copy
from typing import Any

import torch
from torch import nn

from pipeline.topicfm.backbone import FPN
from pipeline.topicfm.coarse_matching import (
    cell_centres,
    chunked_mutual_matches,
    dual_softmax_matrix,
    matches_from_matrix,
)
from pipeline.topicfm.fine_matching import FineNetwork, crop_windows, refine, windows_from_padded
from pipeline.topicfm.topic_transformer import TopicFormer, image_topic_distribution

VARIANTS = ("fast", "plus")
FINE_CHUNK = 512  # window pairs per fine-network call (see TopicFM._refine)

# The authors' published configurations (src/config/default.py + configs/megadepth_test_topicfm*.py).
_FAST_CONF: dict[str, Any] = {
    "variant": "fast",
    "fpn": {"initial_dim": 128, "block_dims": [128, 192, 256, 384]},
    "coarse": {
        "d_model": 256,
        "nhead": 2,
        "attention": "full",
        "n_topics": 100,
        "n_seed_layers": 5,
        "n_topic_transformers": 1,
        "n_samples": 0,
    },
    "fine": {"d_model": 128, "n_mlp_mixer_blocks": 2, "window": 5},
    "match": {"thr": 0.25, "border_rm": 2},
}
_PLUS_CONF: dict[str, Any] = copy.deepcopy(_FAST_CONF)
_PLUS_CONF["variant"] = "plus"
_PLUS_CONF["coarse"].update({"nhead": 8, "attention": "linear", "n_topic_transformers": 2, "n_samples": 8})


def default_conf(variant: str) -> dict[str, Any]:
    """A fresh copy of the full published configuration of ``variant`` ('fast' or 'plus')."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown TopicFM variant {variant!r}; choose 'fast' or 'plus'")
    return copy.deepcopy(_FAST_CONF if variant == "fast" else _PLUS_CONF)


class TopicFM(nn.Module):
    """TopicFM matcher network; ``forward`` takes and returns dicts of tensors (batch size 1).

    ``sparse_fine_max_share``: the 1/2 fine map is computed only on the tiles that the windows of
    the coarse matches touch when they are at most this share of all tiles (the whole map
    otherwise, where tiling would cost more; 0 always computes the whole map). Either way the
    fine features agree to float rounding, and with no match no fine map is computed at all.
    """

    def __init__(self, conf: dict[str, Any]) -> None:
        super().__init__()
        self.conf = copy.deepcopy(conf)
        c = self.conf["coarse"]
        self.backbone = FPN(conf["fpn"]["initial_dim"], conf["fpn"]["block_dims"])
        self.coarse_net = TopicFormer(
            d_model=c["d_model"],
            nhead=c["nhead"],
            attention=c["attention"],
            n_topics=c["n_topics"],
            n_seed_layers=c["n_seed_layers"],
            n_topic_transformers=c["n_topic_transformers"],
            n_samples=c["n_samples"],
        )
        f = self.conf["fine"]
        self.fine_net = FineNetwork(f["d_model"], f["window"] ** 2, f["n_mlp_mixer_blocks"])
        self.sparse_fine_max_share = 0.7

    def prepare_for_inference(self) -> TopicFM:
        """Eval mode, BatchNorm folded into the convolutions, channels_last backbone; returns self.

        Call after loading the weights (the state dict and its strict loading are unchanged; loading
        new weights drops the folded ones). fp32 outputs equal the unprepared model's to rounding.
        """
        self.eval()
        self.backbone.set_channels_last()
        self.backbone.fuse()
        return self

    def forward(
        self,
        data: dict[str, torch.Tensor],
        chunk_size: int | None = 1024,
        return_conf_matrix: bool = False,
        with_topics: bool = True,
    ) -> dict[str, torch.Tensor]:
        """Match ``data['image0']`` and ``data['image1']`` ((1, 1, H, W), gray in [0, 1], sides % 16 == 0).

        ``chunk_size``: rows per chunk of the memory-efficient coarse matching; None materialises
        the full dual-softmax matrix (the authors' way). ``return_conf_matrix`` adds
        ``conf_matrix`` (1, L, S) (computed in full: only for small inputs).
        Returns ``mkpts0_c``/``mkpts1_c``, ``mkpts0_f``/``mkpts1_f`` ((M, 2) network-input
        pixels, x first), ``mconf`` (M,), ``i_ids``/``j_ids`` (coarse cell indices), ``hw0_c``/``hw1_c``
        and, with ``with_topics``, ``topic_probs0``/``topic_probs1`` ((1, L, K) per-cell topic
        distributions; TopicFM-fast does not need them to match, so without it they are not computed).
        """
        image0, image1 = data["image0"], data["image1"]
        if image0.shape[0] != 1 or image1.shape[0] != 1:
            raise ValueError("TopicFM forward takes one image pair (batch size 1)")
        # One image at a time: identical results (BatchNorm in eval mode) and half the peak memory.
        # Only the coarse part now; the fine map waits for the matches.
        coarse0, pyramid0 = self.backbone.encode(image0)
        coarse1, pyramid1 = self.backbone.encode(image1)
        hw0_c, hw1_c = tuple(coarse0.shape[2:]), tuple(coarse1.shape[2:])
        # float32 residual stream in the transformer whatever the autocast precision (cheap at 1/8).
        feat0 = coarse0.flatten(2).transpose(1, 2).float()
        feat1 = coarse1.flatten(2).transpose(1, 2).float()
        del coarse0, coarse1
        fp32_only = contextlib.nullcontext() if self._coarse_net_follows_autocast() else torch.autocast(image0.device.type, enabled=False)
        with fp32_only:
            feat0, feat1, prob0, prob1 = self.coarse_net(feat0, feat1, with_topics=with_topics)

        thr, border = self.conf["match"]["thr"], self.conf["match"]["border_rm"]
        out: dict[str, torch.Tensor] = {}
        if chunk_size is None or return_conf_matrix:
            conf = dual_softmax_matrix(feat0[0].float(), feat1[0].float())
            if return_conf_matrix:
                out["conf_matrix"] = conf.unsqueeze(0)
        if chunk_size is None:
            i_ids, j_ids, mconf_c = matches_from_matrix(conf, thr, border, hw0_c, hw1_c)
        else:
            i_ids, j_ids, mconf_c = chunked_mutual_matches(feat0[0], feat1[0], thr, border, hw0_c, hw1_c, chunk_size)
        del feat0, feat1

        scale_c = image0.shape[2] / hw0_c[0]
        mkpts0_c = cell_centres(i_ids, hw0_c, scale_c)
        mkpts1_c = cell_centres(j_ids, hw1_c, image1.shape[2] / hw1_c[0])
        window = self.conf["fine"]["window"]
        fine_h0, fine_h1 = pyramid0[0].shape[2], pyramid1[0].shape[2]
        if i_ids.numel() > 0:
            win0 = self._fine_windows(pyramid0, i_ids, hw0_c, window)
            del pyramid0
            win1 = self._fine_windows(pyramid1, j_ids, hw1_c, window)
            del pyramid1
            offset0, offset1, mconf_f = self._refine(win0, win1, window)
        else:
            offset0 = offset1 = mkpts0_c.new_zeros(0, 2)
            mconf_f = mconf_c.new_zeros(0)
        to_px0 = (window // 2) * image0.shape[2] / fine_h0
        to_px1 = (window // 2) * image1.shape[2] / fine_h1
        out.update(
            {
                "i_ids": i_ids,
                "j_ids": j_ids,
                "mkpts0_c": mkpts0_c,
                "mkpts1_c": mkpts1_c,
                "mkpts0_f": mkpts0_c + offset0.float() * to_px0,
                "mkpts1_f": mkpts1_c + offset1.float() * to_px1,
                "mconf": mconf_f.float() * mconf_c,
                "hw0_c": torch.tensor(hw0_c),
                "hw1_c": torch.tensor(hw1_c),
            }
        )
        if with_topics:
            out["topic_probs0"], out["topic_probs1"] = prob0, prob1
        return out

    def _refine(self, win0: torch.Tensor, win1: torch.Tensor, window: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Fine network and refinement of (M, W*W, C) window pairs, FINE_CHUNK windows at a time.

        Every window pair is independent, so chunking changes no result; it keeps each of the
        network's tensors a few MB instead of hundreds (its copies, GELUs and LayerNorms are
        memory-bound): 3.7 s -> 1.5 s in fp32 at 10k matches on a 2-core Xeon.
        """
        parts = []
        for start in range(0, win0.shape[0], FINE_CHUNK):
            w0, w1, score0 = self.fine_net(win0[start : start + FINE_CHUNK], win1[start : start + FINE_CHUNK])
            parts.append(refine(w0, w1, score0, window))
        return tuple(torch.cat(p) for p in zip(*parts))  # type: ignore[return-value]

    def _coarse_net_follows_autocast(self) -> bool:
        """Whether the coarse transformer may run under the caller's autocast (bf16 / fp16).

        TopicFM+ routes every cell by its argmax topic (covisible-topic selection, in-topic
        attention), and reduced precision flips those discrete choices: on the fixture pair fp16
        kept 33% and bf16 75% of the fp32 coarse matches, bf16 with this stage in fp32 95%. So
        TopicFM+'s coarse transformer always runs in fp32; TopicFM-fast's (no routing) follows
        the autocast.
        """
        return self.conf["coarse"]["n_samples"] == 0

    def _fine_windows(self, pyramid: tuple, ids: torch.Tensor, hw_c: tuple[int, int], window: int) -> torch.Tensor:
        """(M, W*W, C) fine windows of cells ``ids``, from the needed tiles or the whole fine map."""
        fine_hw = tuple(pyramid[0].shape[2:])
        stride = fine_hw[0] // hw_c[0]
        need = self.backbone.window_tiles(ids, hw_c[1], fine_hw, stride, window)
        if need.float().mean().item() <= self.sparse_fine_max_share:
            padded = self.backbone.fine_map_tiles(pyramid, need, pad=window // 2)
            return windows_from_padded(padded, ids, hw_c[1], stride, window, pad=window // 2)
        return crop_windows(self.backbone.decode_fine(pyramid)[0], ids, hw_c[1], stride, window)

    def image_topics(self, image: torch.Tensor) -> torch.Tensor:
        """Image-level topic distribution theta (K,) of ONE image (1, 1, H, W).

        One backbone pass (coarse part only), context pooling of the topic tokens against this
        image's coarse features alone, per-cell theta_i = softmax_k(<F_i, T_hat_k> / sqrt(C)), then
        theta = L1-normalised sum over cells (Eq. covisible_topic_selection).
        """
        coarse, _ = self.backbone.encode(image)
        feat = coarse.flatten(2).transpose(1, 2).float()
        seeds = self.coarse_net.pool_topics(feat)
        prob = torch.softmax(self.coarse_net.topic_logits(feat, seeds).float(), dim=-1)
        return image_topic_distribution(prob)[0]


def expected_state_dict_shapes(conf: dict[str, Any]) -> dict[str, tuple[int, ...]]:
    """Key -> shape map of the state dict a TopicFM with ``conf`` holds (built on the meta device)."""
    with torch.device("meta"):
        model = TopicFM(conf)
    return {k: tuple(v.shape) for k, v in model.state_dict().items()}
