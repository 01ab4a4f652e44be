"""Coarse-level topic modelling: context pooling, topic inference and context merging.

Paper (TopicFM+, Sec. "Topic Inference -- Context Pooling" and "Context Merging"):

* context pooling (Eq. context_pooling): learnable topic tokens T_k attend to the coarse features
  of BOTH images, T_hat = CA(T, F_c), through ``len(layer_names)`` ("seed") attention layers;
* topic inference (Eq. topic_infer_norm): theta_{i,k} = softmax_k <T_hat_k, F_i>. The authors'
  code divides the dot product by sqrt(C) (C = d_model) before the softmax; we do the same. The
  argmax topic of a cell is unaffected, the probabilities (and so TopicFM+'s covisible-topic
  ranking) are;
* context merging, TopicFM-fast (Eq. efficient_context_merging): F_hat = CA(F, T_hat), with
  ``2 * n_topic_transformers`` cross-attention layers (``feat_aug``), each image separately;
* context merging, TopicFM+ (Eqs. covisible_topic_selection, in_topic_feature_augmentation): the
  image-level distributions theta^A, theta^B (L1-normalised sums of theta_i) give
  theta^covis = L1-normalise(theta^A * theta^B); the K_co = ``n_samples`` most covisible topics are
  kept and, for each, the cells whose argmax topic it is go through self- then cross-attention
  (``feat_aug[2t]`` then ``feat_aug[2t+1]`` for t < n_topic_transformers). Quirks of the authors'
  code we keep because they change outputs: the cross-attention for image B uses image A's already
  updated features; cells of a selected topic are replaced by their updated features, and if a
  selected topic is absent from one of the two images, that topic's cells in the other image are
  set to ZERO (``(1 - selected) * F + updated`` with nothing updated); cells of unselected topics
  keep their backbone features.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def linear_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Linear attention of Katharopoulos et al. (feature map elu+1) on (N, L, H, D) tensors.

    Same operation order as the authors (values divided by their length then multiplied back,
    which only guards fp16 range), so fp32 results agree to rounding.
    """
    q = F.elu(q) + 1
    k = F.elu(k) + 1
    length = v.shape[1]
    kv = torch.einsum("nshd,nshv->nhdv", k, v / length)
    z = 1 / (torch.einsum("nlhd,nhd->nlh", q, k.sum(dim=1)) + eps)
    return torch.einsum("nlhd,nhdv,nlh->nlhv", q, kv, z) * length


def full_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Softmax attention softmax(q k^T / sqrt(D)) v on (N, L, H, D) tensors.

    On CUDA the fused kernel (scaled_dot_product_attention) is used. On CPU it is written out as
    the authors do: the fused kernel's different summation order moves the fixture's dual-softmax
    scores by ~2e-5, beyond the 1e-5 equivalence tolerance, and the matrices here are small
    (K topic tokens on one side), so the explicit form costs little.
    """
    if q.is_cuda:
        return F.scaled_dot_product_attention(q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2)).transpose(1, 2)
    weights = torch.softmax(torch.einsum("nlhd,nshd->nlsh", q / q.shape[3] ** 0.5, k), dim=2)
    return torch.einsum("nlsh,nshd->nlhd", weights, v)


class AttentionLayer(nn.Module):
    """The LoFTR encoder layer used everywhere in TopicFM's coarse stage.

    message = LN(merge(attn(q(x), k(src), v(src)))); out = x + LN(MLP([x, message])).
    """

    def __init__(self, d_model: int, nhead: int, attention: str) -> None:
        super().__init__()
        if attention not in ("full", "linear"):
            raise ValueError(f"attention must be 'full' or 'linear', got {attention!r}")
        self.nhead = nhead
        self.attention = attention
        self.q_proj = nn.Linear(d_model, d_model, bias=False)
        self.k_proj = nn.Linear(d_model, d_model, bias=False)
        self.v_proj = nn.Linear(d_model, d_model, bias=False)
        self.merge = nn.Linear(d_model, d_model, bias=False)
        self.mlp = nn.Sequential(
            nn.Linear(2 * d_model, 2 * d_model, bias=False), nn.GELU(), nn.Linear(2 * d_model, d_model, bias=False)
        )
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)

    def forward(self, x: torch.Tensor, source: torch.Tensor) -> torch.Tensor:
        """Update x (N, L, C) with a message attended from source (N, S, C)."""
        n, _, c = x.shape
        q = self.q_proj(x).view(n, -1, self.nhead, c // self.nhead)
        k = self.k_proj(source).view(n, -1, self.nhead, c // self.nhead)
        v = self.v_proj(source).view(n, -1, self.nhead, c // self.nhead)
        attend = full_attention if self.attention == "full" else linear_attention
        message = self.norm1(self.merge(attend(q, k, v).reshape(n, -1, c)))
        return x + self.norm2(self.mlp(torch.cat([x, message], dim=2)))


class TopicFormer(nn.Module):
    """Topic inference and context merging on the two images' flattened coarse features."""

    def __init__(
        self,
        d_model: int,
        nhead: int,
        attention: str,
        n_topics: int,
        n_seed_layers: int,
        n_topic_transformers: int,
        n_samples: int,
    ) -> None:
        super().__init__()
        self.d_model = d_model
        self.n_samples = n_samples
        self.n_topic_transformers = n_topic_transformers
        self.layers = nn.ModuleList(AttentionLayer(d_model, nhead, attention) for _ in range(n_seed_layers))
        self.feat_aug = nn.ModuleList(
            AttentionLayer(d_model, nhead, attention) for _ in range(2 * n_topic_transformers)
        )
        self.seed_tokens = nn.Parameter(torch.randn(n_topics, d_model))
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)

    def pool_topics(self, feat: torch.Tensor) -> torch.Tensor:
        """Context pooling: refine the topic tokens against features (N, L, C); returns (N, K, C)."""
        seeds = self.seed_tokens.unsqueeze(0).expand(feat.shape[0], -1, -1)
        for layer in self.layers:
            seeds = layer(seeds, feat)
        return seeds

    def topic_logits(self, feat: torch.Tensor, seeds: torch.Tensor) -> torch.Tensor:
        """Per-cell topic logits <F_i, T_hat_k> / sqrt(C) (the authors' scaling); (N, L, K)."""
        return torch.einsum("nlc,nkc->nlk", feat, seeds / self.d_model**0.5)

    def forward(
        self, feat0: torch.Tensor, feat1: torch.Tensor, with_topics: bool = True
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """Return merged features (N, L, C), (N, S, C) and topic probabilities (N, L, K), (N, S, K).

        TopicFM-fast (n_samples == 0) needs no topic probabilities to merge: without
        ``with_topics`` they are not computed and None is returned in their place.
        """
        n_cells0 = feat0.shape[1]
        feat = torch.cat((feat0, feat1), dim=1)
        seeds = self.pool_topics(feat)
        prob0 = prob1 = None
        if with_topics or self.n_samples > 0:
            prob = F.softmax(self.topic_logits(feat, seeds).float(), dim=-1)
            prob0, prob1 = prob[:, :n_cells0], prob[:, n_cells0:]
        del feat
        if self.n_samples == 0:
            for layer in self.feat_aug:
                feat0 = layer(feat0, seeds)
                feat1 = layer(feat1, seeds)
        else:
            feat0, feat1 = self._in_topic_merging(feat0, feat1, prob0, prob1)
        return feat0, feat1, prob0, prob1

    def _in_topic_merging(
        self, feat0: torch.Tensor, feat1: torch.Tensor, prob0: torch.Tensor, prob1: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """TopicFM+: self/cross attention inside each of the K_co most covisible topics (batch 1)."""
        if feat0.shape[0] != 1:
            raise ValueError("TopicFM+ in-topic attention is implemented for batch size 1")
        theta = F.normalize(image_topic_distribution(prob0) * image_topic_distribution(prob1), p=1, dim=-1)
        selected = torch.topk(theta[0], self.n_samples).indices
        labels0, labels1 = prob0[0].argmax(-1), prob1[0].argmax(-1)
        keep0 = ~torch.isin(labels0, selected)
        keep1 = ~torch.isin(labels1, selected)
        out0 = feat0[0].float() * keep0[:, None]
        out1 = feat1[0].float() * keep1[:, None]
        for topic in selected.tolist():  # K_co (8) topics, not matches
            in0 = (labels0 == topic).nonzero(as_tuple=True)[0]
            in1 = (labels1 == topic).nonzero(as_tuple=True)[0]
            if in0.numel() == 0 or in1.numel() == 0:
                continue  # authors' quirk: the other image's cells of this topic stay zero
            f0, f1 = feat0[:, in0], feat1[:, in1]
            for t in range(self.n_topic_transformers):
                self_attn, cross_attn = self.feat_aug[2 * t], self.feat_aug[2 * t + 1]
                f0 = self_attn(f0, f0)
                f1 = self_attn(f1, f1)
                f0 = cross_attn(f0, f1)
                f1 = cross_attn(f1, f0)
            out0[in0] = f0[0].float()
            out1[in1] = f1[0].float()
        return out0.unsqueeze(0), out1.unsqueeze(0)


def image_topic_distribution(prob: torch.Tensor) -> torch.Tensor:
    """Image-level topic distribution theta (Eq. covisible_topic_selection): L1-normalised sum of theta_i.

    ``prob``: (N, L, K) per-cell topic probabilities; returns (N, K).
    """
    return F.normalize(prob.sum(dim=1), p=1, dim=-1)
