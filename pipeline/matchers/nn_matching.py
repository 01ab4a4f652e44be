"""Descriptor matching for SIFT: nearest neighbours, Lowe's ratio test and the mutual check, with the
same matches whichever search finds them.

The plain computation (:func:`match_descriptors_reference`) forms the full float32 similarity matrix
(N0 x N1: 64M entries at 8k keypoints), then ``topk(2)`` over its rows and ``argmax`` over its
columns. The ``fp32`` search does the same one block of rows at a time (the per-column maxima carried
from block to block), so no full matrix is written: 2x faster at 8k x 8k on an AMD EPYC, where the
full matrix is memory-bound. :func:`match_descriptors` can also find the same matches in two steps:

1. a candidate search: every (row, column) whose exact similarity may be among the row's two
   largest, or may reach a claimed column's best; either from bfloat16 products
   (:mod:`pipeline.matchers.bf16_search`, fast with AMX / AVX-512 BF16) or from float32 products on
   a GPU (:class:`DenseSearch`), each with a bound on its error, so no candidate that matters is lost;
2. exact float32 re-scoring of the candidates on the CPU, then the ratio test and the mutual check
   on those exact values (:func:`exact_matches`).

Which search runs is :func:`pipeline.infra.hardware.sift_search`'s decision (``matcher.sift.precision`` and
``matcher.sift.device``). The exact values come from the same float32 BLAS kernel as one big product
(:func:`_exact_dots`): with MKL they equal its entries bit for bit in our runs (Intel AMX and AMD
AVX2 machines), so ties, near-ties and confidences come out as in the plain computation (MKL does
not promise that without its conditional numerical reproducibility mode; a differing last bit
changes a match only where two similarities, or a ratio and its threshold, agree to ~1e-7).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Protocol

import numpy as np
import torch

from pipeline.matchers.bf16_search import CHUNK, SLACK, Bf16Search, pad_rows

SEARCHES = ("fp32", "bf16", "cuda")
SMALL_PRODUCT = 1 << 18  # N0 * N1 below this: the plain float32 path (as fast at that size)
_GROUP, _GROUP_COLS = 16, 64  # exact re-scoring: rows of x x columns of y per product
_DENSE_BLOCK = 1 << 24  # entries per float32 product block of the dense search (64 MB)
_PLAIN_BLOCK = 1 << 22  # entries per block of the plain search (16 MB: 512 rows at 8k; 512-1024 rows were
                        # fastest at 8k x 8k, 1 and 2 threads, AMD EPYC)

Matches = tuple[np.ndarray, np.ndarray, np.ndarray]


class CandidateSearch(Protocol):
    """Finds the (row, column) pairs whose exact similarity may matter (see the module docstring)."""

    def rows(self, ratio: float) -> tuple[torch.Tensor, torch.Tensor]:
        """(qi, dj) sorted by qi then dj: every column that may be among row qi's two largest."""
        ...

    def columns(self, cols: torch.Tensor, thresholds: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(ci, ri) sorted by ci then ri: every row whose similarity to ``cols[ci]`` may reach ``thresholds[ci]``."""
        ...


def match_descriptors_reference(d0: np.ndarray, d1: np.ndarray, ratio: float, mutual: bool) -> Matches:
    """Plain float32 matching: full similarity matrix, ``topk(2)`` per row, ``argmax`` per column.

    Returns ``(i0, i1, confidence)``: indices into ``d0`` and ``d1`` of the kept matches (nearest /
    second-nearest L2 distance below ``ratio``; with ``mutual``, also the nearest neighbour of its
    nearest neighbour) and ``1 - ratio`` (float32). Needs N1 >= 2.
    """
    with torch.inference_mode():
        x, y = _normalised(d0), _normalised(d1)
        sim = x @ y.T
        top = sim.topk(2, dim=1)
        keep, conf = _ratio_test(top.values[:, 0], top.values[:, 1], ratio)
        j1 = top.indices[:, 0]
        if mutual:
            keep &= sim.argmax(dim=0)[j1] == torch.arange(len(j1))
        i0 = torch.nonzero(keep).squeeze(1)
        return i0.numpy(), j1[i0].numpy(), conf[i0].numpy().astype(np.float32)


def match_descriptors(d0: np.ndarray, d1: np.ndarray, ratio: float, mutual: bool, search: str = "bf16",
                      small_product: int = SMALL_PRODUCT, threads: int | None = 1) -> Matches:
    """The matches of :func:`match_descriptors_reference`, found by ``search`` (one of ``SEARCHES``):
    ``fp32`` is the plain computation; ``bf16`` and ``cuda`` search candidates, then re-score them
    exactly. Problems with ``N0 * N1 < small_product`` (or N1 <= ``CHUNK`` for bf16) take the plain path.

    ``threads``: torch threads for the bf16 search (restored after; None: as set). The default 1 is
    deliberate: the search is ~100 short operations, and each multi-threaded one waits for every
    thread, so as soon as another process wants the cores (2 shared cores here) 2 threads ran 3-10x
    slower than 1; on idle cores 2 threads gain ~1.5x. Parallelise across pairs instead. Exactly equal
    similarities go to the lowest index, as ``argmax`` does (``topk`` leaves the order of tied
    nearest neighbours unspecified; with ``ratio <= 1`` such a tie is kept only when both distances
    are 0, i.e. duplicate descriptors). Deterministic, and independent of the thread count.
    """
    if search not in SEARCHES:
        raise ValueError(f"unknown descriptor search {search!r}; choose one of {', '.join(SEARCHES)}")
    n0, n1 = len(d0), len(d1)
    if search == "fp32" or n0 * n1 < small_product or (search == "bf16" and n1 <= CHUNK):
        return _plain_blocked(d0, d1, ratio, mutual)
    with _torch_threads(threads if search == "bf16" else None), torch.inference_mode():
        x, y = _normalised(d0), _normalised(d1)
        finder: CandidateSearch = Bf16Search(x, y) if search == "bf16" else DenseSearch(x, y, "cuda")
        return exact_matches(x, y, finder, ratio, mutual)


def _plain_blocked(d0: np.ndarray, d1: np.ndarray, ratio: float, mutual: bool) -> Matches:
    """:func:`match_descriptors_reference` one block of rows at a time: per block the float32 product,
    ``topk(2)`` of its rows and the maxima of its columns; a column's argmax is the first row reaching
    its maximum (an earlier block wins ties, as ``argmax`` does)."""
    with torch.inference_mode():
        x, y = _normalised(d0), _normalised(d1)
        n0, n1 = len(x), len(y)
        block = max(1, min(n0, _PLAIN_BLOCK // max(1, n1)))
        s1, s2, j1 = torch.empty(n0), torch.empty(n0), torch.empty(n0, dtype=torch.long)
        col_max, col_arg = torch.full((n1,), -torch.inf), torch.zeros(n1, dtype=torch.long)
        buf = torch.empty(block, n1)
        for s in range(0, n0, block):
            e = min(s + block, n0)
            sim = buf[: e - s]
            torch.mm(x[s:e], y.T, out=sim)
            top = sim.topk(2, dim=1)
            s1[s:e], s2[s:e], j1[s:e] = top.values[:, 0], top.values[:, 1], top.indices[:, 0]
            if mutual:
                m, arg = sim.max(dim=0)
                better = m > col_max
                col_max[better], col_arg[better] = m[better], arg[better] + s
        keep, conf = _ratio_test(s1, s2, ratio)
        if mutual:
            keep &= col_arg[j1] == torch.arange(n0)
        i0 = torch.nonzero(keep).squeeze(1)
        return i0.numpy(), j1[i0].numpy(), conf[i0].numpy().astype(np.float32)


def exact_matches(x: torch.Tensor, y: torch.Tensor, finder: CandidateSearch, ratio: float, mutual: bool) -> Matches:
    """Ratio test and mutual check on exact float32 similarities of the candidates ``finder`` gives
    (``x``, ``y``: unit descriptors on the CPU)."""
    qi, dj = finder.rows(ratio)
    val = _exact_dots(x, y, qi, dj)
    rows, first, second = _top_two(qi, dj, val)  # rows the ratio test may keep (>= 2 candidates)
    keep, conf = _ratio_test(val[first], val[second], ratio)
    rows, s1, j1, conf = rows[keep], val[first][keep], dj[first][keep], conf[keep]
    if mutual and len(rows):
        cols, claim = torch.unique(j1, return_inverse=True)
        # A column's exact maximum is at least the exact similarity of its best claimant.
        best = torch.full((len(cols),), -torch.inf).scatter_reduce(0, claim, s1, "amax")
        ci, ri = finder.columns(cols, best)
        cval = _exact_dots(x, y, ri, cols[ci])
        claimed, winner, _ = _top_two(ci, ri, cval)  # argmax row of each claimed column
        assert len(claimed) == len(cols)  # every column's run holds at least its claimants
        mutual_ok = ri[winner][claim] == rows
        rows, j1, conf = rows[mutual_ok], j1[mutual_ok], conf[mutual_ok]
    return rows.numpy(), j1.numpy(), conf.numpy().astype(np.float32)


class DenseSearch:
    """Candidates from float32 products on ``device`` (the GPU path; any device works, tests use the CPU).

    The device's float32 dot product and the CPU's are each within gamma_D |x| |y| of the exact one
    (D-term accumulation, TF32 off), so they differ by at most ``2 gamma_D``: every column whose CPU
    similarity reaches the row's second largest has a device value within ``4 gamma_D`` of the
    device's second largest, and every row reaching a column's threshold a device value within
    ``2 gamma_D`` of it. Products run in blocks of rows (``_DENSE_BLOCK`` entries).
    """

    def __init__(self, x: torch.Tensor, y: torch.Tensor, device: str) -> None:
        self.x, self.y = x.to(device), y.to(device)
        dim = x.shape[1]
        gamma = dim * 2.0**-23 / (1 - dim * 2.0**-23)
        self.margin = 4 * gamma * 1.01 + SLACK

    def _search(self, q: torch.Tensor, db: torch.Tensor, floor: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        block = max(1, _DENSE_BLOCK // max(1, len(db)))
        out_q, out_d = [], []
        with _no_tf32():
            for s in range(0, len(q), block):
                sim = q[s : s + block] @ db.T
                if floor is None:
                    low = sim.topk(2, dim=1).values[:, 1] - self.margin
                else:
                    low = floor[s : s + block].to(sim.device, sim.dtype) - self.margin
                r, c = torch.nonzero(sim >= low[:, None], as_tuple=True)
                out_q.append((r + s).cpu())
                out_d.append(c.cpu())
        return torch.cat(out_q), torch.cat(out_d)

    def rows(self, ratio: float) -> tuple[torch.Tensor, torch.Tensor]:
        """(qi, dj): every column within the margin of row qi's second largest similarity."""
        return self._search(self.x, self.y, None)

    def columns(self, cols: torch.Tensor, thresholds: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(ci, ri): every row within the margin of ``thresholds[ci]`` or above it for column ``cols[ci]``."""
        return self._search(self.y[cols.to(self.y.device)], self.x, thresholds.float())


@contextlib.contextmanager
def _no_tf32() -> Iterator[None]:
    """float32 products in full float32 on CUDA (TF32 would break the error bound), restored after."""
    before = torch.backends.cuda.matmul.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = False
    try:
        yield
    finally:
        torch.backends.cuda.matmul.allow_tf32 = before


@contextlib.contextmanager
def _torch_threads(threads: int | None) -> Iterator[None]:
    """Run the block with ``threads`` torch threads (None: unchanged), then restore the setting."""
    before = torch.get_num_threads()
    if threads is None or threads == before:
        yield
        return
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _normalised(d: np.ndarray) -> torch.Tensor:
    """float32 descriptors scaled to unit L2 norm (``torch.nn.functional.normalize``)."""
    return torch.nn.functional.normalize(torch.from_numpy(np.ascontiguousarray(d, np.float32)), dim=1)


def _ratio_test(s1: torch.Tensor, s2: torch.Tensor, ratio: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Keep mask and ``1 - ratio`` from the two largest similarities (elementwise float32)."""
    d1 = (2.0 - 2.0 * s1).clamp_min(0.0).sqrt()
    d2 = (2.0 - 2.0 * s2).clamp_min(0.0).sqrt()
    r = d1 / d2.clamp_min(1e-12)
    return r < ratio, 1.0 - r


def _exact_dots(x: torch.Tensor, y: torch.Tensor, i: torch.Tensor, j: torch.Tensor) -> torch.Tensor:
    """float32 dot products ``x[i[n]] . y[j[n]]``, computed the way ``x @ y.T`` computes them.

    Pairs are grouped by blocks of ``_GROUP`` consecutive rows of ``x``; each block meets (up to
    ``_GROUP_COLS`` at a time) the columns its pairs need in one batched float32 matrix product,
    the same BLAS kernel as the full product. With MKL this reproduced the reference's entries bit
    for bit in our runs (a per-pair dot product, summed in another order, agrees with only ~20-70%
    of them and is otherwise off in the last bits).
    """
    if len(i) == 0:
        return torch.zeros(0, dtype=torch.float32)
    n1 = len(y)
    block = torch.div(i, _GROUP, rounding_mode="floor")
    pairs, inverse = torch.unique(block * n1 + j, return_inverse=True)  # sorted by block, column
    p_block, p_col = torch.div(pairs, n1, rounding_mode="floor"), pairs % n1
    counts = torch.unique_consecutive(p_block, return_counts=True)[1]
    rank = torch.arange(len(pairs)) - torch.repeat_interleave(torch.cumsum(counts, 0) - counts, counts)
    new = rank % _GROUP_COLS == 0  # a new (block, column slice) product starts here
    product = torch.cumsum(new.long(), 0) - 1
    slot = rank % _GROUP_COLS
    cols = torch.zeros(int(product[-1]) + 1, _GROUP_COLS, dtype=torch.long)  # padding: column 0
    cols[product, slot] = p_col
    xs = pad_rows(x, _GROUP).view(-1, _GROUP, x.shape[1])[p_block[new]]
    prods = torch.bmm(xs, y[cols].transpose(1, 2))  # (products, _GROUP, _GROUP_COLS)
    return prods[product[inverse], i % _GROUP, slot[inverse]]


def _top_two(group: torch.Tensor, idx: torch.Tensor, val: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per run of equal ``group``: the group, and the positions of its largest and second-largest val.

    ``group`` must be sorted and ``idx`` ascending within each run; ties go to the lowest ``idx``.
    A run of length one gives its only position twice.
    """
    order = torch.sort(val, descending=True, stable=True).indices  # keeps idx order among ties
    order = order[torch.sort(group[order], stable=True).indices]
    groups, counts = torch.unique_consecutive(group, return_counts=True)
    starts = torch.cumsum(counts, 0) - counts
    return groups, order[starts], order[starts + (counts > 1).long()]
