"""OpenCV SIFT / RootSIFT features with mutual-nearest-neighbour and ratio-test matching."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from pipeline.config import defaults
from pipeline.images import to_gray

if TYPE_CHECKING:
    import torch

# Options and their defaults: the ``matcher.sift`` section of configs/default.yaml (documented there).
default_conf: dict[str, Any] = defaults("matcher.sift")


@dataclass
class SiftFeatures:
    """Keypoints (x, y in original pixels, pixel centres at integers) and descriptors of one image."""

    keypoints: np.ndarray  # float32 (N, 2)
    descriptors: np.ndarray  # float32 (N, 128)


def resize_longest(image: np.ndarray, max_size: int | None) -> tuple[np.ndarray, float, float]:
    """Downscale so the longest side is at most ``max_size``; return the image and x/y scale factors.

    The factors map a resized pixel centre back with ``x_orig = (x + 0.5) * sx - 0.5``.
    """
    h, w = image.shape[:2]
    if not max_size or max(h, w) <= max_size:
        return image, 1.0, 1.0
    scale = max_size / float(max(h, w))
    nw, nh = max(1, round(w * scale)), max(1, round(h * scale))
    resized = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA)
    return resized, w / nw, h / nh


class SiftMatcher:
    """SIFT (optionally RootSIFT) matcher; ``extract`` + ``match_features`` let callers cache features."""

    name = "sift"
    shares_keypoints = True  # the same detections serve every pair: merging needs no grid

    def __init__(self, **conf: Any) -> None:
        unknown = set(conf) - set(default_conf)
        if unknown:
            raise ValueError(f"unknown SIFT options {sorted(unknown)}; known: {sorted(default_conf)}")
        self.conf = {**default_conf, **conf}
        self._sift = cv2.SIFT_create(
            nfeatures=int(self.conf["max_keypoints"]), contrastThreshold=float(self.conf["contrast_threshold"])
        )

    def signature(self) -> dict:
        """Settings that change the matches (used as the cache key of the matches file)."""
        return {"name": self.name, **self.conf}

    def extract(self, image: np.ndarray) -> SiftFeatures:
        """Detect keypoints and compute (Root)SIFT descriptors, in original-image coordinates."""
        gray, sx, sy = resize_longest(to_gray(image), self.conf["max_size"])
        kps, desc = self._sift.detectAndCompute(gray, None)
        if desc is None or not kps:
            return SiftFeatures(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32))
        xy = np.array([kp.pt for kp in kps], dtype=np.float64)
        # cv2 can return the same location twice (two orientations); keep the first of each.
        _, first = np.unique(np.round(xy, 3), axis=0, return_index=True)
        first.sort()
        xy, desc = xy[first], desc[first].astype(np.float32)
        xy[:, 0] = (xy[:, 0] + 0.5) * sx - 0.5
        xy[:, 1] = (xy[:, 1] + 0.5) * sy - 0.5
        if self.conf["root_sift"]:
            desc /= np.abs(desc).sum(axis=1, keepdims=True) + 1e-8
            desc = np.sqrt(desc)
        return SiftFeatures(xy.astype(np.float32), desc)

    def match_features(self, f0: SiftFeatures, f1: SiftFeatures) -> dict[str, np.ndarray]:
        """Match two feature sets: ratio test on L2 distances, optionally mutual nearest neighbours.

        Descriptors are unit-normalised, so distances come from dot products. The matches are those
        of the plain float32 computation (:func:`match_descriptors_reference`: full similarity
        matrix, ``topk(2)`` per row, ``argmax`` per column), found faster by
        :func:`match_descriptors` (bf16 candidate search, exact float32 re-scoring).
        """
        if len(f0.keypoints) < 2 or len(f1.keypoints) < 2:
            return {
                "keypoints0": np.zeros((0, 2), np.float32),
                "keypoints1": np.zeros((0, 2), np.float32),
                "confidence": np.zeros((0,), np.float32),
            }
        i0, i1, conf = match_descriptors(
            f0.descriptors, f1.descriptors, float(self.conf["ratio"]), bool(self.conf["mutual"])
        )
        return {"keypoints0": f0.keypoints[i0], "keypoints1": f1.keypoints[i1], "confidence": conf}

    def match(self, image0: np.ndarray, image1: np.ndarray) -> dict[str, np.ndarray]:
        """Match two images (numpy uint8 gray or RGB); keypoints are in original pixels."""
        return self.match_features(self.extract(image0), self.extract(image1))


# --- Descriptor matching --------------------------------------------------------------------------
#
# The plain computation (``match_descriptors_reference``) forms the full float32 similarity matrix
# (N0 x N1: 64M entries at 8k keypoints), then ``topk(2)`` over its rows and ``argmax`` over its
# columns; it is memory-bound and slow. ``match_descriptors`` finds the same matches in two steps:
#
# 1. Candidate search in bfloat16 (AMX / AVX-512 BF16 matrix products, several times faster than
#    float32), one block of rows at a time, so no full matrix exists. bf16 similarities are compared
#    as int16 keys (ordered like the values), and only cheap reductions run over a block: a max per
#    chunk of ``_CHUNK`` columns, then a look inside the few chunks whose max reaches the row's
#    threshold. Rows whose ratio test fails for every value the bounds allow are dropped here.
# 2. Exact float32 re-scoring of the candidates, then the ratio test and the mutual check on those
#    exact values (the mutual check searches the claimed columns the same way).
#
# The candidate sets are provably complete: ``_bf16_error_bounds`` bounds the error of the bf16
# product before its final rounding (inputs rounded to bf16, float32 accumulation), that rounding is
# monotone and to nearest (checked in the tests), and each threshold is lowered by the bound (see
# ``_candidates``). The exact values come from the same float32 BLAS kernel as one big product
# (``_exact_dots``): with MKL they equal its entries bit for bit in our runs, so ties, near-ties and
# confidences come out as in the plain computation (MKL does not promise that without its
# conditional numerical reproducibility mode; a differing last bit changes a match only where two
# similarities, or a ratio and its threshold, agree to ~1e-7).

_CHUNK = 128  # columns per chunk of the chunk-max reduction (rows need >= 2 chunks: N1 > _CHUNK)
_BLOCK_ROWS = 1024  # query rows per bf16 product block (1024 x 8k bf16: 16 MB; few blocks: few thread syncs)
_SMALL_PRODUCT = 1 << 18  # N0 * N1 below this: the plain float32 path (as fast at that size)
_GROUP, _GROUP_COLS = 16, 64  # exact re-scoring: rows of x x columns of y per product
_INT16_MIN, _INT16_MAX = -32768, 32767
_SLACK = 1e-6  # absorbs float32 rounding of the distances and ratios, and of the bounds themselves


def match_descriptors_reference(
    d0: np.ndarray, d1: np.ndarray, ratio: float, mutual: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Plain float32 matching: full similarity matrix, ``topk(2)`` per row, ``argmax`` per column.

    Returns ``(i0, i1, confidence)``: indices into ``d0`` and ``d1`` of the kept matches (nearest /
    second-nearest L2 distance below ``ratio``; with ``mutual``, also the nearest neighbour of its
    nearest neighbour) and ``1 - ratio`` (float32). Needs N1 >= 2.
    """
    import torch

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


def match_descriptors(
    d0: np.ndarray,
    d1: np.ndarray,
    ratio: float,
    mutual: bool,
    small_product: int = _SMALL_PRODUCT,
    threads: int | None = 1,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Same matches as :func:`match_descriptors_reference`, without the full float32 matrix.

    bf16 candidate search, then exact float32 re-scoring (see the comment above ``_CHUNK``).
    Problems with ``N0 * N1 < small_product`` or N1 <= ``_CHUNK`` take the plain path.

    ``threads``: torch threads for the call (restored after; None: as set). The default 1 is
    deliberate: the search is ~100 short operations, and each multi-threaded one waits for every
    thread, so as soon as another process wants the cores (2 shared cores here) 2 threads ran 3-10x
    slower than 1; on idle cores 2 threads gain ~1.5x. Parallelise across pairs instead. Exactly equal
    similarities go to the lowest index, as ``argmax`` does (``topk`` leaves the order of tied
    nearest neighbours unspecified; with ``ratio <= 1`` such a tie is kept only when both distances
    are 0, i.e. duplicate descriptors). Deterministic, and independent of the thread count.
    """
    import torch

    n0, n1 = len(d0), len(d1)
    if n0 * n1 < small_product or n1 <= _CHUNK:
        return match_descriptors_reference(d0, d1, ratio, mutual)
    with _torch_threads(threads), torch.inference_mode():
        x, y = _normalised(d0), _normalised(d1)
        xb, yb = x.bfloat16(), y.bfloat16()
        signed = bool((x < 0).any() or (y < 0).any())  # (Root)SIFT never is
        err_x, err_y = _bf16_error_bounds(x, xb, y, yb)

        # Rows: every column whose exact similarity may be among the row's two largest.
        qi, dj = _candidates(xb, _pad_rows(yb, _CHUNK), n1, signed, err_x, ratio=ratio)
        val = _exact_dots(x, y, qi, dj)
        rows, first, second = _top_two(qi, dj, val)  # rows the ratio test may keep (>= 2 candidates)
        keep, conf = _ratio_test(val[first], val[second], ratio)
        rows, s1, j1, conf = rows[keep], val[first][keep], dj[first][keep], conf[keep]

        if mutual and len(rows):
            cols, claim = torch.unique(j1, return_inverse=True)
            # A column's exact maximum is at least the exact similarity of its best claimant.
            best = torch.full((len(cols),), -torch.inf).scatter_reduce(0, claim, s1, "amax")
            ci, ri = _candidates(yb[cols], _pad_rows(xb, _CHUNK), n0, signed, err_y[cols], thresholds=best)
            cval = _exact_dots(x, y, ri, cols[ci])
            claimed, winner, _ = _top_two(ci, ri, cval)  # argmax row of each claimed column
            assert len(claimed) == len(cols)  # every column's run holds at least its claimants
            mutual_ok = ri[winner][claim] == rows
            rows, j1, conf = rows[mutual_ok], j1[mutual_ok], conf[mutual_ok]
        return rows.numpy(), j1.numpy(), conf.numpy().astype(np.float32)


@contextlib.contextmanager
def _torch_threads(threads: int | None) -> Iterator[None]:
    """Run the block with ``threads`` torch threads (None: unchanged), then restore the setting."""
    import torch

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
    import torch

    return torch.nn.functional.normalize(torch.from_numpy(np.ascontiguousarray(d, np.float32)), dim=1)


def _ratio_test(s1: torch.Tensor, s2: torch.Tensor, ratio: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Keep mask and ``1 - ratio`` from the two largest similarities (elementwise float32)."""
    d1 = (2.0 - 2.0 * s1).clamp_min(0.0).sqrt()
    d2 = (2.0 - 2.0 * s2).clamp_min(0.0).sqrt()
    r = d1 / d2.clamp_min(1e-12)
    return r < ratio, 1.0 - r


def _bf16_error_bounds(
    x: torch.Tensor, xb: torch.Tensor, y: torch.Tensor, yb: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-row bounds (float64) on |float32 value of xb.yb - float32 dot product x.y|.

    ``err_x[i]`` holds for the pair (i, j) with any j, ``err_y[j]`` for any i. The bf16 product's
    entries are these float32 values rounded to the nearest bf16. With rounding errors
    ``ex = x - xb``, ``ey = y - yb``: |x.y - xb.yb| <= |ex| |y| + |xb| |ey| (Cauchy-Schwarz), and
    float32 accumulation of D terms adds at most gamma_D |xb| |yb| (gamma_D |x| |y| for x.y), with
    the unit roundoff doubled in case of directed rounding, plus D flushed denormals.
    """
    import torch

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
        return (inputs + gamma * (nb_a * nb_b.max() + n_a * n_b.max()) + dim * 2.0**-126) * 1.01 + _SLACK

    return bound(ex, nx, nxb, ey, ny, nyb), bound(ey, ny, nyb, ex, nx, nxb)


def _pad_rows(t: torch.Tensor, multiple: int) -> torch.Tensor:
    """Append zero rows up to a multiple of ``multiple`` rows (their keys are masked out later)."""
    import torch

    extra = -len(t) % multiple
    return torch.cat([t, t.new_zeros(extra, t.shape[1])]) if extra else t


def _to_keys_(k: torch.Tensor) -> torch.Tensor:
    """In place: bf16 bit patterns (viewed as int16) -> int16 keys ordered like the values.

    Consecutive keys are consecutive bf16 numbers. Non-negative numbers keep their bits (so their
    keys need no conversion); negative ones get their low 15 bits flipped. The map is an involution.
    """
    return k.bitwise_xor_((k >> 15) & 0x7FFF)


def _key_values(keys: torch.Tensor) -> torch.Tensor:
    """float64 values of int16 keys."""
    import torch

    return _to_keys_(keys.clone()).view(torch.bfloat16).double()


def _rounding_interval(keys: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Bounds (float64) on the numbers that round to bf16 key ``keys``: midpoints to the neighbours."""
    import torch

    k = keys.int()
    low = (k - 1).clamp_min(_INT16_MIN).to(torch.int16)
    high = (k + 1).clamp_max(_INT16_MAX).to(torch.int16)
    v = _key_values(keys)
    return (v + _key_values(low)) / 2, (v + _key_values(high)) / 2


def _floor_keys(values: torch.Tensor) -> torch.Tensor:
    """int16 keys of the largest bf16 numbers <= ``values`` (float64).

    Rounding is monotone, so anything that rounds from ``>= values`` has a key ``>=`` these.
    """
    import torch

    nearest = values.bfloat16()
    k = _to_keys_(nearest.view(torch.int16).clone()).int() - (nearest.double() > values).int()
    return k.clamp_min(_INT16_MIN).to(torch.int16)


def _candidates(
    q: torch.Tensor,
    db: torch.Tensor,
    n_db: int,
    signed: bool,
    err: torch.Tensor,
    ratio: float | None = None,
    thresholds: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Pairs (query row, database row) whose exact similarity may matter, from a bf16 search.

    ``q`` (bf16, Nq x D) is matched against ``db`` (bf16, padded to a multiple of ``_CHUNK`` rows,
    the first ``n_db`` real); ``err`` (float64, Nq): :func:`_bf16_error_bounds` of the queries.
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
    import torch

    nq, n_pad = len(q), len(db)
    n_chunks = n_pad // _CHUNK
    buf = torch.empty(min(_BLOCK_ROWS, nq), n_pad, dtype=torch.bfloat16)
    out_q, out_d = [], []
    for s in range(0, nq, _BLOCK_ROWS):
        e = min(s + _BLOCK_ROWS, nq)
        prod = buf[: e - s]
        torch.mm(q[s:e], db.T, out=prod)
        keys = prod.view(torch.int16)
        if signed:
            _to_keys_(keys)
        if n_pad > n_db:
            keys[:, n_db:] = _INT16_MIN
        chunks = keys.view(e - s, n_chunks, _CHUNK)
        chunk_max = chunks.amax(dim=2)
        if thresholds is None:
            assert ratio is not None and n_chunks >= 2
            top = chunk_max.topk(2, dim=1).values
            s1_max = _rounding_interval(top[:, 0])[1] + err[s:e] + _SLACK
            s2_min = _rounding_interval(top[:, 1])[0] - err[s:e] - _SLACK
            d1_sq, d2_sq = (2.0 - 2.0 * s1_max).clamp_min(0.0), 2.0 - 2.0 * s2_min
            hopeless = (d2_sq > 0) & (d1_sq >= (ratio * (1 + _SLACK)) ** 2 * d2_sq)
            thr = _floor_keys(s2_min - err[s:e])
            thr[hopeless] = _INT16_MAX  # no finite bf16 number has this key
        else:
            thr = _floor_keys(thresholds[s:e] - err[s:e])
        r, c = torch.nonzero(chunk_max >= thr[:, None], as_tuple=True)
        k, t = torch.nonzero(chunks[r, c] >= thr[r, None], as_tuple=True)
        out_q.append(r[k] + s)
        out_d.append(c[k] * _CHUNK + t)
    return torch.cat(out_q), torch.cat(out_d)


def _exact_dots(x: torch.Tensor, y: torch.Tensor, i: torch.Tensor, j: torch.Tensor) -> torch.Tensor:
    """float32 dot products ``x[i[n]] . y[j[n]]``, computed the way ``x @ y.T`` computes them.

    Pairs are grouped by blocks of ``_GROUP`` consecutive rows of ``x``; each block meets (up to
    ``_GROUP_COLS`` at a time) the columns its pairs need in one batched float32 matrix product,
    the same BLAS kernel as the full product. With MKL this reproduced the reference's entries bit
    for bit in our runs (a per-pair dot product, summed in another order, agrees with only ~20-70%
    of them and is otherwise off in the last bits).
    """
    import torch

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
    xs = _pad_rows(x, _GROUP).view(-1, _GROUP, x.shape[1])[p_block[new]]
    prods = torch.bmm(xs, y[cols].transpose(1, 2))  # (products, _GROUP, _GROUP_COLS)
    return prods[product[inverse], i % _GROUP, slot[inverse]]


def _top_two(
    group: torch.Tensor, idx: torch.Tensor, val: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per run of equal ``group``: the group, and the positions of its largest and second-largest val.

    ``group`` must be sorted and ``idx`` ascending within each run; ties go to the lowest ``idx``.
    A run of length one gives its only position twice.
    """
    import torch

    order = torch.sort(val, descending=True, stable=True).indices  # keeps idx order among ties
    order = order[torch.sort(group[order], stable=True).indices]
    groups, counts = torch.unique_consecutive(group, return_counts=True)
    starts = torch.cumsum(counts, 0) - counts
    return groups, order[starts], order[starts + (counts > 1).long()]
