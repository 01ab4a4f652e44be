"""IMC 2024: camera-centre mAA after an exhaustive similarity registration to the GT.

Reimplements ``register_by_Horn`` (with ``inl_cf=0, strict_cf=-1``: every triplet is
tried) and ``mAA_on_cameras`` of the official metric, vectorised over triplets. The official metric tries all
n(n-1)(n-2)/6 triplets (10.6 million at 400 cameras: minutes, and gigabytes to list them); above ``MAX_TRIPLETS``
(about 107 cameras) a seeded random sample of that many distinct triplets is tried, in the same order, and the
score is an approximation (every model is still refitted on its inliers, so on a good reconstruction the best
model is found among far fewer hypotheses). For each
threshold the best model is the one with the most inliers, ties broken by the smaller
sum of squared errors over all cameras, then by the earlier candidate (the order the
original loops visit them in), which is exactly what the original's sequential update keeps.
"""

from __future__ import annotations

from itertools import combinations

import numpy as np

from pipeline.metrics.rotations import camera_centres

MIN_CAMERAS = 3
"""Cameras of the minimal model, discounted from every threshold's count (``to_dec``)."""
# The official metric's per-scene camera-centre thresholds (metres): IMC2024 ships no thresholds file, they
# are written in its metric code. Scenes it does not list take the default row (that of every non-transparent scene).
SCENE_THRESHOLDS: dict[str, tuple[float, ...]] = {
    "multi-temporal-temple-baalshamin": (0.025, 0.05, 0.1, 0.2, 0.5, 1.0),
    "pond": (0.025, 0.05, 0.1, 0.2, 0.5, 1.0),
    "transp_obj_glass_cylinder": (0.0025, 0.005, 0.01, 0.02, 0.05, 0.1),
    "transp_obj_glass_cup": (0.0025, 0.005, 0.01, 0.02, 0.05, 0.1),
    "church": (0.025, 0.05, 0.1, 0.2, 0.5, 1.0),
    "lizard": (0.025, 0.05, 0.1, 0.2, 0.5, 1.0),
    "dioscuri": (0.025, 0.05, 0.1, 0.2, 0.5, 1.0),
}
DEFAULT_THRESHOLDS = (0.025, 0.05, 0.1, 0.2, 0.5, 1.0)
_EPS = np.finfo(float).eps * 4.0
_WORK_ITEMS = 2_000_000  # triplets x cameras x thresholds evaluated per chunk
MAX_TRIPLETS = 200_000  # every triplet up to this many (107 cameras), a seeded sample of this many above
SAMPLE_SEED = 0


def triplets_to_try(n: int, limit: int = MAX_TRIPLETS) -> np.ndarray:
    """The camera triplets (i < j < k) the registration tries, in lexicographic order: all of them up to ``limit``,
    else ``limit`` distinct ones drawn with ``SAMPLE_SEED``."""
    if n * (n - 1) * (n - 2) // 6 <= limit:
        return np.fromiter(combinations(range(n), 3), dtype=np.dtype((np.int64, 3)))
    rng = np.random.default_rng(SAMPLE_SEED)
    codes = np.zeros(0, np.int64)
    while len(codes) < limit:
        drawn = np.sort(rng.integers(0, n, (2 * limit, 3)), axis=1)
        drawn = drawn[(drawn[:, 0] < drawn[:, 1]) & (drawn[:, 1] < drawn[:, 2])]
        codes = np.unique(np.concatenate([codes, (drawn[:, 0] * n + drawn[:, 1]) * n + drawn[:, 2]]))
    codes = np.sort(rng.choice(codes, limit, replace=False))
    return np.stack([codes // (n * n), codes // n % n, codes % n], axis=1)


def _quaternion_matrices(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (B, 3, 3) of quaternions (B, 4), wxyz, normalised as ``quaternion_matrix`` does."""
    n = np.sum(q * q, axis=-1)
    small = n < _EPS
    q = q * np.sqrt(2.0 / np.where(small, 1.0, n))[:, None]
    o = q[:, :, None] * q[:, None, :]
    R = np.empty((len(q), 3, 3))
    R[:, 0, 0] = 1.0 - o[:, 2, 2] - o[:, 3, 3]
    R[:, 0, 1] = o[:, 1, 2] - o[:, 3, 0]
    R[:, 0, 2] = o[:, 1, 3] + o[:, 2, 0]
    R[:, 1, 0] = o[:, 1, 2] + o[:, 3, 0]
    R[:, 1, 1] = 1.0 - o[:, 1, 1] - o[:, 3, 3]
    R[:, 1, 2] = o[:, 2, 3] - o[:, 1, 0]
    R[:, 2, 0] = o[:, 1, 3] - o[:, 2, 0]
    R[:, 2, 1] = o[:, 2, 3] + o[:, 1, 0]
    R[:, 2, 2] = 1.0 - o[:, 1, 1] - o[:, 2, 2]
    R[small] = np.eye(3)
    return R


def _fit_similarity(S: np.ndarray, mu0: np.ndarray, mu1: np.ndarray, var0: np.ndarray, var1: np.ndarray,
                    horn: bool) -> tuple[np.ndarray, np.ndarray]:
    """Batched similarity ``dst ~ A src + b`` (``affine_matrix_from_points`` without shear) from moments.

    ``S`` (B, 3, 3) is ``sum_p (src_p - mu0)_i (dst_p - mu1)_j``, ``var0``/``var1`` (B,) the summed
    squared deviations from the centroids ``mu0``/``mu1`` (B, 3). ``horn`` picks Horn's quaternion
    method (the minimal fits), otherwise Kabsch's SVD with the reflection fix (the refits).
    """
    if horn:
        N = np.zeros((len(S), 4, 4))  # lower triangle only, as the original builds it
        xx, yy, zz = S[:, 0, 0], S[:, 1, 1], S[:, 2, 2]
        N[:, 0, 0] = xx + yy + zz
        N[:, 1, 0] = S[:, 1, 2] - S[:, 2, 1]
        N[:, 1, 1] = xx - yy - zz
        N[:, 2, 0] = S[:, 2, 0] - S[:, 0, 2]
        N[:, 2, 1] = S[:, 0, 1] + S[:, 1, 0]
        N[:, 2, 2] = yy - xx - zz
        N[:, 3, 0] = S[:, 0, 1] - S[:, 1, 0]
        N[:, 3, 1] = S[:, 2, 0] + S[:, 0, 2]
        N[:, 3, 2] = S[:, 1, 2] + S[:, 2, 1]
        N[:, 3, 3] = zz - xx - yy
        evals, V = np.linalg.eigh(N)
        q = np.take_along_axis(V, np.argmax(evals, axis=1)[:, None, None], axis=2)[:, :, 0]
        R = _quaternion_matrices(q)
    else:
        U, _, Vh = np.linalg.svd(np.swapaxes(S, 1, 2))  # SVD of sum dst src^T
        R = U @ Vh
        flip = np.linalg.det(R) < 0.0
        R[flip] -= 2.0 * U[flip, :, 2, None] * Vh[flip, None, 2, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        A = R * np.sqrt(var1 / var0)[:, None, None]
    b = mu1 - (A @ mu0[:, :, None])[:, :, 0]
    return A, b


def _horn_triplets(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Horn similarity of each triplet: ``src``/``dst`` (B, 3 points, 3)."""
    mu0, mu1 = src.mean(axis=1), dst.mean(axis=1)
    v0, v1 = src - mu0[:, None], dst - mu1[:, None]
    S = np.einsum("bpi,bpj->bij", v0, v1)
    return _fit_similarity(S, mu0, mu1, np.sum(v0 * v0, axis=(1, 2)), np.sum(v1 * v1, axis=(1, 2)), horn=True)


def _kabsch_subsets(src: np.ndarray, dst: np.ndarray, masks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Kabsch similarity on each subset ``masks`` (C, n) of the correspondences ``src``/``dst`` (n, 3)."""
    w = masks.astype(np.float64)
    count = w.sum(axis=1)
    mu0 = (w @ src) / count[:, None]
    mu1 = (w @ dst) / count[:, None]
    S = (w @ (src[:, :, None] * dst[:, None, :]).reshape(-1, 9)).reshape(-1, 3, 3)
    S -= count[:, None, None] * mu0[:, :, None] * mu1[:, None, :]
    var0 = w @ np.sum(src * src, axis=1) - count * np.sum(mu0 * mu0, axis=1)
    var1 = w @ np.sum(dst * dst, axis=1) - count * np.sum(mu1 * mu1, axis=1)
    return _fit_similarity(S, mu0, mu1, var0, var1, horn=False)


def _squared_errors(A: np.ndarray, b: np.ndarray, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Squared distances (B, n) between the transformed ``src`` (n, 3) and ``dst`` (n, 3)."""
    moved = src[None] @ np.swapaxes(A, 1, 2) + b[:, None, :]
    return np.sum((moved - dst[None]) ** 2, axis=2)


def register_by_horn(pred_centres: np.ndarray, gt_centres: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """Registration error (n_valid, K) of every finite predicted centre under each threshold's best model.

    Over camera triplets (all of them, or a sample above ``MAX_TRIPLETS``): a Horn fit per triplet, a Kabsch refit on each distinct
    inlier set of more than 2 cameras (once, in the order the original first meets it), and per threshold the refit with the most inliers
    (then the least total squared error) wins. Non-finite predicted centres are dropped;
    cameras with no model get an infinite error.
    """
    pred = np.asarray(pred_centres, dtype=np.float64).reshape(-1, 3)
    gt = np.asarray(gt_centres, dtype=np.float64).reshape(-1, 3)
    th2 = np.asarray(thresholds, dtype=np.float64).reshape(-1) ** 2
    valid = np.all(np.isfinite(pred), axis=1)
    pred, gt = pred[valid], gt[valid]
    if len(pred):  # centre both sets: the registration is translation-equivariant, the moments get exact;
        # the median, so that one absurdly far centre (which just fails to register) cannot swamp the others
        pred, gt = pred - np.median(pred, axis=0), gt - np.median(gt, axis=0)
    with np.errstate(over="ignore"):
        near = np.isfinite(np.sum(pred * pred, axis=1)) & np.isfinite(np.sum(gt * gt, axis=1))
    if not near.all():  # a centre too far to square would turn the moments into NaN: it cannot register
        best_err = np.full((len(pred), len(th2)), np.inf)
        best_err[near] = register_by_horn(pred[near], gt[near], thresholds)
        return best_err
    n, k = len(pred), len(th2)
    best_count = np.zeros(k, dtype=np.int64)
    best_sum = np.full(k, np.inf)
    best_err = np.full((n, k), np.inf)
    if n < 3:
        return best_err
    triplets = triplets_to_try(n)
    chunk = max(1, _WORK_ITEMS // (n * k))
    refitted: set[bytes] = set()
    with np.errstate(invalid="ignore", over="ignore"):
        for start in range(0, len(triplets), chunk):
            idx = triplets[start:start + chunk]
            A, b = _horn_triplets(pred[idx], gt[idx])
            inl = _squared_errors(A, b, pred, gt)[:, :, None] < th2  # (B, n, K)
            tri, kk = np.nonzero(inl.sum(axis=1) > 2)  # triplet-major, threshold-minor: the original's order
            # an inlier set refitted before (the original skips repeats within a triplet) gives the
            # identical model, which cannot win the update: refit each distinct set once
            packed = np.packbits(inl[tri, :, kk], axis=1)
            _, first = np.unique(packed.view(np.dtype((np.void, packed.shape[1]))).ravel(), return_index=True)
            first = np.array([i for i in np.sort(first) if packed[i].tobytes() not in refitted], dtype=np.int64)
            if len(first) == 0:
                continue
            refitted.update(packed[i].tobytes() for i in first)
            masks = inl[tri[first], :, kk[first]]
            tri = tri[first]
            A, b = _kabsch_subsets(pred, gt, masks)
            err = _squared_errors(A, b, pred, gt)  # (C, n)
            total = np.sum(err, axis=1)
            counts = np.sum(err[:, :, None] < th2, axis=1)  # (C, K)
            order = np.arange(len(tri))
            for q in range(k):
                c = np.lexsort((order, total, -counts[:, q]))[0]
                if counts[c, q] > best_count[q] or (counts[c, q] == best_count[q] and total[c] < best_sum[q]):
                    best_count[q], best_sum[q] = counts[c, q], total[c]
                    best_err[:, q] = np.sqrt(err[c])
    return best_err


def mAA_on_cameras(errors: np.ndarray, thresholds: np.ndarray, n_gt: int, skip_top_thresholds: int = 0) -> float:
    """``sum_k max(0, #(err_k < th_k) - 3) / (K (n_gt - 3))`` over thresholds after the first ``skip_top_thresholds``."""
    th = np.asarray(thresholds, dtype=np.float64).reshape(-1)[skip_top_thresholds:]
    err = np.asarray(errors, dtype=np.float64).reshape(-1, len(th) + skip_top_thresholds)[:, skip_top_thresholds:]
    numerator = np.sum(np.maximum(np.sum(err < th[None], axis=0) - MIN_CAMERAS, 0))
    if numerator == 0:
        return 0.0
    return float(numerator / (len(th) * (n_gt - MIN_CAMERAS)))


def score_centres(gt_centres: np.ndarray, pred_centres: np.ndarray, thresholds: np.ndarray,
                  n_gt: int | None = None, skip_top_thresholds: int = 0) -> float:
    """mAA of aligned centres (n, 3); rows with non-finite predictions count as unregistered.

    ``n_gt`` is the number of GT cameras of the scene (default n), the denominator.
    """
    gt_centres = np.asarray(gt_centres, dtype=np.float64).reshape(-1, 3)
    err = register_by_horn(pred_centres, gt_centres, thresholds)
    return mAA_on_cameras(err, thresholds, len(gt_centres) if n_gt is None else n_gt, skip_top_thresholds)


def score_scene(gt_R: np.ndarray, gt_t: np.ndarray, pred_R: np.ndarray, pred_t: np.ndarray,
                thresholds: np.ndarray) -> float:
    """IMC2024 mAA of one scene from aligned poses (N, 3, 3), (N, 3); NaN predicted poses mean missing."""
    return score_centres(camera_centres(gt_R, gt_t), camera_centres(pred_R, pred_t), thresholds)
