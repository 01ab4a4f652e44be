"""Coarse matching: dual-softmax confidence, threshold, border removal and mutual nearest neighbours.

Paper Eq. dual_softmax: P_c = DualSoft(<F_hat^A_i, F_hat^B_j>). As in the authors' code the
similarity is scaled by 1/sqrt(C) (C = coarse d_model, no extra temperature):
s_ij = <f_i, f_j> / sqrt(C), P_c[i, j] = softmax_j(s)[i, j] * softmax_i(s)[i, j].

A cell pair (i, j) is a match iff P_c[i, j] > thr, P_c[i, j] is the maximum of its row AND of its
column (mutual nearest neighbour, computed on the whole matrix), and neither cell lies within
``border`` cells of its image's edge. Matches are sorted by decreasing confidence.

Two implementations with the same result:

* :func:`dual_softmax_matrix` + :func:`matches_from_matrix` materialise the L x S matrix (the
  authors' way; used for the fixture comparison and the benchmark baseline);
* :func:`chunked_mutual_matches` never holds it: pass 1 accumulates the row and column
  log-sum-exp of s over row chunks; since P_c = exp(2 s_ij - lse_row_i - lse_col_j), the column
  argmax of P_c is argmax_i (2 s_ij - lse_row_i), found in pass 1 too, and the row argmax is
  argmax_j (2 s_ij - lse_col_j), which pass 2 finds only for the rows that are some column's best
  with P_c > thr (the only rows that can hold a match). Memory is
  O((chunk + L / chunk) * S) instead of O(L * S); the matched confidences equal the full matrix's to float32
  rounding (measured <= 3e-5 on the fixtures, the matches themselves identical).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

# Column sums of a chunk below this are recomputed with their own shift (see _chunk_logsumexp_one_exp).
SAFE_COLUMN_SUM = 1e-30
# Exponents are clamped here before exp: float32 exp of anything lower gives a subnormal or zero
# result, and that slow path costs ~100x a normal one on x86 (measured: 3.1 s vs 0.03 s for 6.5M
# values at -88). exp(-87) = 1.6e-38 is negligible next to every sum it enters (see below).
MIN_EXPONENT = -87.0


def similarity(feat0: torch.Tensor, feat1: torch.Tensor) -> torch.Tensor:
    """Scaled similarity s = f0 f1^T / sqrt(C) for (L, C) and (S, C) features; (L, S)."""
    return (feat0 @ feat1.transpose(0, 1)) / feat0.shape[-1] ** 0.5


def dual_softmax_matrix(feat0: torch.Tensor, feat1: torch.Tensor) -> torch.Tensor:
    """Full dual-softmax confidence matrix for (L, C) and (S, C) features (memory O(L * S))."""
    with torch.autocast(feat0.device.type, enabled=False):
        return _dual_softmax_matrix(feat0.float(), feat1.float())


def _dual_softmax_matrix(feat0: torch.Tensor, feat1: torch.Tensor) -> torch.Tensor:
    """:func:`dual_softmax_matrix` in the current precision."""
    s = similarity(feat0, feat1)
    return F.softmax(s, 0) * F.softmax(s, 1)


def border_mask(hw: tuple[int, int], border: int, device: torch.device) -> torch.Tensor:
    """Boolean (h * w,) mask of coarse cells at least ``border`` cells away from every edge."""
    h, w = hw
    ok = torch.zeros(h, w, dtype=torch.bool, device=device)
    if h > 2 * border and w > 2 * border:
        ok[border : h - border, border : w - border] = True
    return ok.flatten()


def _finalise(
    i_ids: torch.Tensor, j_ids: torch.Tensor, conf: torch.Tensor, keep: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Keep the selected candidate pairs and sort them by decreasing confidence."""
    i_ids, j_ids, conf = i_ids[keep], j_ids[keep], conf[keep]
    order = torch.argsort(conf, descending=True, stable=True)
    return i_ids[order], j_ids[order], conf[order]


def matches_from_matrix(
    conf: torch.Tensor, thr: float, border: int, hw0: tuple[int, int], hw1: tuple[int, int]
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Mutual-NN matches (i_ids, j_ids, conf) from a full (L, S) confidence matrix."""
    j_best = conf.argmax(dim=1)
    i_best = conf.argmax(dim=0)
    i_ids = torch.arange(conf.shape[0], device=conf.device)
    c = conf[i_ids, j_best]
    keep = (i_best[j_best] == i_ids) & (c > thr)
    keep &= border_mask(hw0, border, conf.device) & border_mask(hw1, border, conf.device)[j_best]
    return _finalise(i_ids, j_best, c, keep)


def _chunk_logsumexp_one_exp(s: torch.Tensor, work: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Row and column log-sum-exp of a similarity chunk (max-shifted, exact) with one exponential pass.

    E = exp(s - m_row) gives the row sums; the column sums are w^T E with w_i = exp(m_i - M),
    M the chunk maximum: a vector-matrix product instead of a column max and a second exp pass.
    Terms below exp(MIN_EXPONENT) = 1.6e-38 are counted as that (or lost to float32 underflow), so a
    column sum of at least SAFE_COLUMN_SUM is off by less than 2e-5 of itself (1024 rows); when any column sum is smaller
    (features with a very wide similarity range) the chunk's columns are redone exactly.
    """
    row_max = s.amax(dim=1)
    torch.sub(s, row_max[:, None], out=work).clamp_min_(MIN_EXPONENT).exp_()
    row_lse = work.sum(dim=1).log_().add_(row_max)
    top = row_max.max()
    col_sum = torch.mv(work.transpose(0, 1), (row_max - top).exp_())
    if bool(col_sum.min() < SAFE_COLUMN_SUM):
        col_max = s.amax(dim=0)
        torch.sub(s, col_max[None, :], out=work).clamp_min_(MIN_EXPONENT).exp_()
        return row_lse, work.sum(dim=0).log_().add_(col_max)
    return row_lse, col_sum.log_().add_(top)


def chunked_mutual_matches(
    feat0: torch.Tensor,
    feat1: torch.Tensor,
    thr: float,
    border: int,
    hw0: tuple[int, int],
    hw1: tuple[int, int],
    chunk: int = 1024,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The same matches as :func:`matches_from_matrix` without materialising the L x S matrix.

    Work is done in float32 (features are upcast, autocast is off), ``chunk`` rows of the
    similarity at a time, in two reused (chunk, S) buffers.

    * Pass 1, per chunk: exact lse_row_i (one exp pass; column sums as a vector-matrix product,
      see :func:`_chunk_logsumexp_one_exp`), lse_col accumulated over chunks, and the chunk's
      column maxima of log P_c. These need no lse_col: for a fixed column j, log P_c[i, j] =
      2 (s_ij - lse_row_i / 2) - lse_col_j, and lse_row_i is complete within the chunk.
    * A column's best row i*(j) can only give a match when P_c[i*(j), j] > thr. Only for those
      columns is i*(j) found, again in the chunk that holds the maximum (values only in pass 1:
      a max with indices over every entry costs three times as much), and pass 2 visits only
      those rows (about the match count, instead of every row).
    * Pass 2, on those rows: log P_c = 2 s_ij - lse_row_i - lse_col_j as one addmm (the row term
      folded in as an extra feature column; 2 / sqrt(C) is a power of two for the published
      widths, so the scaling is exact) and its row argmax. Row i and its best column j are a
      match iff i*(j) = i (mutual) and P_c > thr; the confidence is exp(log P_c) of that product.
    """
    with torch.autocast(feat0.device.type, enabled=False):
        return _chunked_mutual_matches(feat0.float(), feat1.float(), thr, border, hw0, hw1, chunk)


def _chunked_mutual_matches(
    feat0: torch.Tensor,
    feat1: torch.Tensor,
    thr: float,
    border: int,
    hw0: tuple[int, int],
    hw1: tuple[int, int],
    chunk: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`chunked_mutual_matches` on float32 features."""
    n0, n1 = feat0.shape[0], feat1.shape[0]
    device = feat0.device
    if n0 == 0 or n1 == 0:
        empty = torch.zeros(0, dtype=torch.long, device=device)
        return empty, empty.clone(), torch.zeros(0, device=device)
    chunk = max(1, min(chunk, n0))
    sim_buf = torch.empty(chunk, n1, device=device)
    work_buf = torch.empty(chunk, n1, device=device)
    scaled0 = feat0 / feat0.shape[-1] ** 0.5
    right = feat1.transpose(0, 1)
    lse_row = torch.empty(n0, device=device)
    lse_col = torch.full((n1,), -float("inf"), device=device)
    starts = range(0, n0, chunk)
    chunk_best = torch.empty(len(starts), n1, device=device)  # per chunk: max_i (s_ij - lse_row_i / 2)
    for c, start in enumerate(starts):  # pass 1
        rows = slice(start, start + chunk)
        r = scaled0[rows].shape[0]
        s = torch.mm(scaled0[rows], right, out=sim_buf[:r])
        lse_row[rows], chunk_col = _chunk_logsumexp_one_exp(s, work_buf[:r])
        lse_col = torch.logaddexp(lse_col, chunk_col)
        torch.amax(torch.sub(s, lse_row[rows, None] / 2, out=work_buf[:r]), dim=0, out=chunk_best[c])
    col_best, best_chunk = chunk_best.max(dim=0)  # the first (lowest) chunk wins ties, like argmax
    possible = (torch.exp(2 * col_best - lse_col) > thr).nonzero(as_tuple=True)[0]
    # The best row of each possible column, found again in its chunk only (a small product per chunk).
    i_best = torch.full((n1,), -1, dtype=torch.long, device=device)
    for c in best_chunk[possible].unique().tolist():
        cols = possible[best_chunk[possible] == c]
        rows = slice(starts[c], starts[c] + chunk)
        t = torch.mm(scaled0[rows], right[:, cols]).sub_(lse_row[rows, None] / 2)
        i_best[cols] = t.argmax(dim=0) + starts[c]
    live = torch.unique(i_best[possible])  # sorted
    # log P_c = 2 s_ij - lse_row_i - lse_col_j in one product: [2 f_i / sqrt(C), -lse_row_i] . [f_j, 1].
    left = torch.cat([feat0[live] * (2 / feat0.shape[-1] ** 0.5), -lse_row[live, None]], dim=1)
    right = torch.cat([right, right.new_ones(1, n1)], dim=0)
    bias = -lse_col[None, :]
    j_best = torch.empty(live.numel(), dtype=torch.long, device=device)
    log_conf = torch.empty(live.numel(), device=device)
    for start in range(0, live.numel(), chunk):  # pass 2: row argmax of log P_c on the possible rows
        rows = slice(start, start + chunk)
        r = left[rows].shape[0]
        log_p = torch.addmm(bias, left[rows], right, out=sim_buf[:r])
        log_conf[rows], j_best[rows] = log_p.max(dim=1)
    conf = log_conf.exp()
    keep = (i_best[j_best] == live) & (conf > thr)
    keep &= border_mask(hw0, border, device)[live] & border_mask(hw1, border, device)[j_best]
    return _finalise(live, j_best, conf, keep)


def cell_centres(ids: torch.Tensor, hw: tuple[int, int], scale: float) -> torch.Tensor:
    """Pixel coordinates (x, y) of coarse cells: (id % w, id // w) * scale, the authors' convention."""
    w = hw[1]
    return torch.stack([ids % w, torch.div(ids, w, rounding_mode="floor")], dim=1).float() * scale
