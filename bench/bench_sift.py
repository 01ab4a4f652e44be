"""Benchmark SIFT descriptor matching per image pair: the old float32 path (full similarity matrix,
``topk(2)`` rows, ``argmax`` columns; kept verbatim below as the baseline) against the current
``SiftMatcher.match_features`` (bf16 candidate search + exact float32 re-scoring), which runs with
one torch thread whatever the setting (see ``match_descriptors``); at 2 threads the last column
times the new path with 2 threads too (``threads=None``).

Features: RootSIFT (``SiftMatcher.extract``: longest side 1600 px, contrast threshold 0.02) of
strecha/fountain-P11 images 0000 and 0001, or, without ../shared, a synthetic pair rendered at
1600x1200. Each size n uses the first n keypoints of an extraction with enough features. Prints one
Markdown table: per-pair time of both (median of interleaved repeats), speed-up, match counts,
whether the matches are identical (indices, and confidences bit for bit) and deterministic, at 1
and 2 torch threads.

    python bench/bench_sift.py                 # 2k, 4k, 8k keypoints, 5 repeats (~1 min here)
    python bench/bench_sift.py --sizes 8000 --repeats 9 --threads 1
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipeline.matchers.sift import SiftFeatures, SiftMatcher, match_descriptors  # noqa: E402

FOUNTAIN = REPO.parent / "shared" / "data" / "imc" / "train" / "strecha" / "fountain-P11" / "images"


def old_match_features(conf: dict, f0: SiftFeatures, f1: SiftFeatures) -> dict[str, np.ndarray]:
    """``SiftMatcher.match_features`` before the bf16 rewrite (the baseline), verbatim."""
    if len(f0.keypoints) < 2 or len(f1.keypoints) < 2:
        return {
            "keypoints0": np.zeros((0, 2), np.float32),
            "keypoints1": np.zeros((0, 2), np.float32),
            "confidence": np.zeros((0,), np.float32),
        }
    with torch.inference_mode():
        d0 = torch.nn.functional.normalize(torch.from_numpy(f0.descriptors), dim=1)
        d1 = torch.nn.functional.normalize(torch.from_numpy(f1.descriptors), dim=1)
        sim = d0 @ d1.T
        top = sim.topk(2, dim=1)
        dist = (2.0 - 2.0 * top.values).clamp_min(0.0).sqrt()
        ratio = dist[:, 0] / dist[:, 1].clamp_min(1e-12)
        idx1 = top.indices[:, 0]
        keep = ratio < float(conf["ratio"])
        if conf["mutual"]:
            nn10 = sim.argmax(dim=0)
            keep &= nn10[idx1] == torch.arange(len(idx1))
        i0 = torch.nonzero(keep).squeeze(1).numpy()
        i1 = idx1[keep].numpy()
        conf_ = (1.0 - ratio[keep]).numpy().astype(np.float32)
    return {"keypoints0": f0.keypoints[i0], "keypoints1": f1.keypoints[i1], "confidence": conf_}


def load_pair() -> tuple[str, list[np.ndarray]]:
    """Two overlapping images: fountain-P11 0000/0001 if present, else a synthetic 1600x1200 pair."""
    if (FOUNTAIN / "0000.jpg").exists():
        return "fountain-P11 0000/0001", [cv2.imread(str(FOUNTAIN / f"000{i}.jpg")) for i in (0, 1)]
    from pipeline.synth import make_scene

    with tempfile.TemporaryDirectory() as tmp:
        scene = make_scene(Path(tmp), n_images=2, size=(1600, 1200))
        return "synthetic 1600x1200", [cv2.imread(str(scene.image_dir / n)) for n in scene.names]


def features(images: list[np.ndarray], n: int) -> tuple[SiftFeatures, SiftFeatures]:
    """RootSIFT features of both images, cut to the first ``n`` keypoints (asks cv2 for more)."""
    matcher = SiftMatcher(max_keypoints=int(n * 1.3) + 500)
    out = []
    for image in images:
        f = matcher.extract(image)
        out.append(SiftFeatures(f.keypoints[:n].copy(), f.descriptors[:n].copy()))
    return out[0], out[1]


def same(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> bool:
    """Same keypoint pairs and bit-identical confidences."""
    return all(np.array_equal(a[k], b[k]) for k in ("keypoints0", "keypoints1", "confidence"))


def verdict(ref: dict[str, np.ndarray], new: dict[str, np.ndarray], deterministic: bool) -> str:
    """'yes' (bit-identical), or what differs."""
    if not deterministic:
        return "NOT deterministic"
    if same(ref, new):
        return "yes"
    if all(np.array_equal(ref[k], new[k]) for k in ("keypoints0", "keypoints1")):
        return f"matches yes; max conf diff {np.abs(ref['confidence'] - new['confidence']).max():.1e}"
    return "NO"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[2000, 4000, 8000])
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()

    source, images = load_pair()
    pairs = {n: features(images, n) for n in args.sizes}
    matcher = SiftMatcher()
    print(f"SIFT matching per pair, {source}; ratio {matcher.conf['ratio']}, mutual {matcher.conf['mutual']};")
    print(f"median of {args.repeats} interleaved repeats (2 shared CPU cores: absolute times drift, ratios less)\n")
    print("| threads | keypoints | old (ms) | new (ms) | speed-up | matches old | matches new | identical "
          "| new, same threads (ms) |")
    print("|---:|---|---:|---:|---:|---:|---:|---|---:|")
    threads0 = torch.get_num_threads()
    for threads in args.threads:
        torch.set_num_threads(threads)
        for f0, f1 in pairs.values():
            ref = old_match_features(matcher.conf, f0, f1)  # warm-up, and the results compared
            new = matcher.match_features(f0, f1)
            deterministic = True
            t_old, t_new, t_same = [], [], []
            for _ in range(args.repeats):
                t = time.perf_counter()
                old_match_features(matcher.conf, f0, f1)
                t_old.append(time.perf_counter() - t)
                t = time.perf_counter()
                again = matcher.match_features(f0, f1)
                t_new.append(time.perf_counter() - t)
                deterministic &= same(new, again)
                if threads > 1:
                    t = time.perf_counter()
                    i0, i1, conf = match_descriptors(
                        f0.descriptors, f1.descriptors, matcher.conf["ratio"], matcher.conf["mutual"], threads=None
                    )
                    t_same.append(time.perf_counter() - t)
                    deterministic &= same(new, {"keypoints0": f0.keypoints[i0], "keypoints1": f1.keypoints[i1],
                                                "confidence": conf})  # 2 threads: same output
            old_ms, new_ms = 1e3 * float(np.median(t_old)), 1e3 * float(np.median(t_new))
            same_ms = f"{1e3 * float(np.median(t_same)):.0f}" if t_same else "="
            print(
                f"| {threads} | {len(f0.keypoints)} x {len(f1.keypoints)} | {old_ms:.0f} | {new_ms:.0f} | "
                f"{old_ms / new_ms:.1f}x | {len(ref['confidence'])} | {len(new['confidence'])} | "
                f"{verdict(ref, new, deterministic)} | {same_ms} |",
                flush=True,
            )
    torch.set_num_threads(threads0)


if __name__ == "__main__":
    main()
