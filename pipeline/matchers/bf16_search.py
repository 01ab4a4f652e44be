"""The bf16 candidate search of SIFT matching: which (query, database) pairs may hold a row's two
largest similarities (or reach a column's threshold), found from one bfloat16 product per block of
rows, with a proven bound on its error, so that no pair that matters is missed.

Used by :mod:`pipeline.matchers.nn_matching` where bf16 products are fast (AMX / AVX-512 BF16, as
:mod:`pipeline.infra.hardware` decides); the matches themselves always come from exact float32 values.

bf16 similarities are compared as int16 keys (ordered like the values), and only cheap reductions
run over a block: a max per chunk of ``CHUNK`` columns, then a look inside the few chunks whose max
reaches the row's threshold. Rows whose ratio test fails for every value the bounds allow are
dropped here. The candidate sets are complete: :func:`error_bounds` bounds the error of the bf16
product before its final rounding (inputs rounded to bf16, float32 accumulation), that rounding is
monotone and to nearest (checked in the tests), and each threshold is lowered by the bound.
"""

from __future__ import annotations

import torch

CHUNK = 128  # columns per chunk of the chunk-max reduction (rows need >= 2 chunks: N1 > CHUNK)
SHAPE_STEP = 256  # both sides of a bf16 product are padded with zero rows to a multiple of this: a few product
# shapes for any keypoint counts (oneDNN keeps state per product shape: one per pair grew memory by ~1 MB a pair)
_BLOCK_ROWS = 1024  # query rows per bf16 product block (1024 x 8k bf16: 16 MB; few blocks: few thread syncs)
_INT16_MIN, _INT16_MAX = -32768, 32767
SLACK = 1e-6  # absorbs float32 rounding of the distances and ratios, and of the bounds themselves


def error_bounds(
    x: torch.Tensor, xb: torch.Tensor, y: torch.Tensor, yb: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-row bounds (float64) on |float32 value of xb.yb - float32 dot product x.y|.

    ``err_x[i]`` holds for the pair (i, j) with any j, ``err_y[j]`` for any i. The bf16 product's
    entries are these float32 values rounded to the nearest bf16. With rounding errors
    ``ex = x - xb``, ``ey = y - yb``: |x.y - xb.yb| <= |ex| |y| + |xb| |ey| (Cauchy-Schwarz), and
    float32 accumulation of D terms adds at most gamma_D |xb| |yb| (gamma_D |x| |y| for x.y), with
    the unit roundoff doubled in case of directed rounding, plus D flushed denormals.
    """
    def norms(t: torch.Tensor) -> torch.Tensor:  # float32 (relative error ~1e-6: inside the 1%)
        return torch.linalg.vector_norm(t, dim=1).double()

    xf, yf = xb.float(), yb.float()
    nx, ny, nxb, nyb = norms(x), norms(y), norms(xf), norms(yf)
    ex, ey = norms(xf.sub_(x)), norms(yf.sub_(y))
    dim = x.shape[1]
    gamma = dim * 2.0**-23 / (1 - dim * 2.0**-23)

    def bound(*a_then_b: torch.Tensor) -> torch.Tensor:  # per row of a, for any row of b
        e_a, n_a, nb_a, e_b, n_b, nb_b = a_then_b
        inputs = e_a * n_b.max() + nb_a * e_b.max()
        return (inputs + gamma * (nb_a * nb_b.max() + n_a * n_b.max()) + dim * 2.0**-126) * 1.01 + SLACK

    return bound(ex, nx, nxb, ey, ny, nyb), bound(ey, ny, nyb, ex, nx, nxb)


def pad_rows(t: torch.Tensor, multiple: int) -> torch.Tensor:
    """Append zero rows up to a multiple of ``multiple`` rows (their keys are masked out later)."""
    extra = -len(t) % multiple
    return torch.cat([t, t.new_zeros(extra, t.shape[1])]) if extra else t


def to_keys_(k: torch.Tensor) -> torch.Tensor:
    """In place: bf16 bit patterns (viewed as int16) -> int16 keys ordered like the values.

    Consecutive keys are consecutive bf16 numbers. Non-negative numbers keep their bits (so their
    keys need no conversion); negative ones get their low 15 bits flipped. The map is an involution.
    """
    return k.bitwise_xor_((k >> 15) & 0x7FFF)


def _key_values(keys: torch.Tensor) -> torch.Tensor:
    """float64 values of int16 keys."""
    return to_keys_(keys.clone()).view(torch.bfloat16).double()


def rounding_interval(keys: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Bounds (float64) on the numbers that round to bf16 key ``keys``: midpoints to the neighbours."""
    k = keys.int()
    low = (k - 1).clamp_min(_INT16_MIN).to(torch.int16)
    high = (k + 1).clamp_max(_INT16_MAX).to(torch.int16)
    v = _key_values(keys)
    return (v + _key_values(low)) / 2, (v + _key_values(high)) / 2


def _floor_keys(values: torch.Tensor) -> torch.Tensor:
    """int16 keys of the largest bf16 numbers <= ``values`` (float64).

    Rounding is monotone, so anything that rounds from ``>= values`` has a key ``>=`` these.
    """
    nearest = values.bfloat16()
    k = to_keys_(nearest.view(torch.int16).clone()).int() - (nearest.double() > values).int()
    return k.clamp_min(_INT16_MIN).to(torch.int16)


def candidates(
    q: torch.Tensor,
    db: torch.Tensor,
    n_db: int,
    signed: bool,
    err: torch.Tensor,
    ratio: float | None = None,
    thresholds: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Pairs (query row, database row) whose exact similarity may matter, from a bf16 search.

    ``q`` (bf16, Nq x D) is matched against ``db`` (bf16, padded to a multiple of ``SHAPE_STEP`` rows,
    the first ``n_db`` real); ``err`` (float64, Nq): :func:`error_bounds` of the queries.
    Exact value S and the float32 value f that the bf16 entry rounds from satisfy |S - f| <= err.
    Either:

    * ``thresholds`` (float64, Nq): every entry with S >= threshold (f >= threshold - err);
    * or top-two search for the ratio test ``ratio``: the two largest chunk maxima ``L1 >= L2`` are
      distinct entries, so the exact second-largest similarity is at least ``s2_min``: the lower end
      of L2's rounding interval minus err. Every entry that may rank first or second has
      S >= s2_min. Rows whose ratio test fails even for nearest ``s1_max`` (upper end of L1's
      interval plus err) and second ``s2_min`` get none.

    Returns int64 ``(qi, dj)``, sorted by ``qi`` then ``dj``.
    """
    nq, n_pad = len(q), len(db)
    n_chunks = n_pad // CHUNK
    q = pad_rows(q, SHAPE_STEP)  # the padded rows' products are computed and never read
    buf = torch.empty(min(_BLOCK_ROWS, len(q)), n_pad, dtype=torch.bfloat16)
    out_q, out_d = [], []
    for s in range(0, nq, _BLOCK_ROWS):
        e = min(s + _BLOCK_ROWS, nq)
        block = min(s + _BLOCK_ROWS, len(q)) - s
        torch.mm(q[s : s + block], db.T, out=buf[:block])
        prod = buf[: e - s]
        keys = prod.view(torch.int16)
        if signed:
            to_keys_(keys)
        if n_pad > n_db:
            keys[:, n_db:] = _INT16_MIN
        chunks = keys.view(e - s, n_chunks, CHUNK)
        chunk_max = chunks.amax(dim=2)
        if thresholds is None:
            assert ratio is not None and n_chunks >= 2
            top = chunk_max.topk(2, dim=1).values
            s1_max = rounding_interval(top[:, 0])[1] + err[s:e] + SLACK
            s2_min = rounding_interval(top[:, 1])[0] - err[s:e] - SLACK
            d1_sq, d2_sq = (2.0 - 2.0 * s1_max).clamp_min(0.0), 2.0 - 2.0 * s2_min
            hopeless = (d2_sq > 0) & (d1_sq >= (ratio * (1 + SLACK)) ** 2 * d2_sq)
            thr = _floor_keys(s2_min - err[s:e])
            thr[hopeless] = _INT16_MAX  # no finite bf16 number has this key
        else:
            thr = _floor_keys(thresholds[s:e] - err[s:e])
        r, c = torch.nonzero(chunk_max >= thr[:, None], as_tuple=True)
        k, t = torch.nonzero(chunks[r, c] >= thr[r, None], as_tuple=True)
        out_q.append(r[k] + s)
        out_d.append(c[k] * CHUNK + t)
    return torch.cat(out_q), torch.cat(out_d)


class Bf16Search:
    """Candidates of matching unit descriptors ``x`` (queries) against ``y`` from bf16 products: every
    pair whose exact float32 similarity may be among a row's two largest (``rows``), or may reach a
    column's threshold (``columns``)."""

    def __init__(self, x: torch.Tensor, y: torch.Tensor) -> None:
        self.xb, self.yb = x.bfloat16(), y.bfloat16()
        self.signed = bool((x < 0).any() or (y < 0).any())  # (Root)SIFT never is
        self.err_x, self.err_y = error_bounds(x, self.xb, y, self.yb)
        self.n0, self.n1 = len(x), len(y)

    def rows(self, ratio: float) -> tuple[torch.Tensor, torch.Tensor]:
        """(qi, dj): every column whose exact similarity may be among row qi's two largest; rows the
        ratio test must reject get none. Sorted by qi, then dj."""
        return candidates(self.xb, pad_rows(self.yb, SHAPE_STEP), self.n1, self.signed, self.err_x, ratio=ratio)

    def columns(self, cols: torch.Tensor, thresholds: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(ci, ri): every row whose exact similarity to column ``cols[ci]`` may reach ``thresholds[ci]``.
        Sorted by ci, then ri."""
        return candidates(self.yb[cols], pad_rows(self.xb, SHAPE_STEP), self.n0, self.signed, self.err_y[cols],
                          thresholds=thresholds)
