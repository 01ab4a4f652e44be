"""Benchmark SIFT descriptor matching per image pair: the full-matrix float32 computation (the
baseline: ``match_descriptors_reference``) against each search of ``match_descriptors``: ``fp32``
(the same products one block of rows at a time) and ``bf16`` (bf16 candidate search + exact float32
re-scoring, one torch thread whatever the setting), and which one ``matcher.sift.precision: auto``
picks on this machine (``pipeline.infra.hardware``). The hardware line comes first: bf16 is fast only
where bf16 products are native (AMX, AVX-512 BF16); elsewhere torch emulates them.

Features: RootSIFT (``SiftMatcher.extract``: longest side 1600 px) of strecha/fountain-P11 images
0000 and 0001, or, without ../shared, a synthetic pair rendered at 1600x1200. Each size n uses the
first n keypoints of an extraction with enough features. Prints one Markdown table: per-pair time of
each (median of interleaved repeats), speed-up against the baseline, match counts and whether the
matches are identical to the baseline's (indices, and confidences bit for bit), at 1 and 2 threads.

    python bench/bench_sift.py                 # 2k, 4k, 8k keypoints, 5 repeats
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

from pipeline.infra import hardware  # noqa: E402
from pipeline.matchers.nn_matching import match_descriptors, match_descriptors_reference  # noqa: E402
from pipeline.matchers.sift import SiftFeatures, SiftMatcher  # noqa: E402

FOUNTAIN = REPO.parent / "shared" / "data" / "imc" / "train" / "strecha" / "fountain-P11" / "images"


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


def verdict(ref: tuple, new: tuple) -> str:
    """'yes' (same indices, bit-identical confidences), or what differs."""
    if not (np.array_equal(ref[0], new[0]) and np.array_equal(ref[1], new[1])):
        return "NO"
    if np.array_equal(ref[2], new[2]):
        return "yes"
    return f"matches yes; max conf diff {np.abs(ref[2] - new[2]).max():.1e}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[2000, 4000, 8000])
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()

    source, images = load_pair()
    pairs = {n: features(images, n) for n in args.sizes}
    matcher = SiftMatcher()
    ratio, mutual = float(matcher.conf["ratio"]), bool(matcher.conf["mutual"])
    print(f"hardware: {hardware.describe()}")
    print(f"matcher.sift.precision=auto picks: {' / '.join(hardware.sift_search('auto', 'cpu'))}")
    print(f"SIFT matching per pair, {source}; ratio {ratio}, mutual {mutual}; median of {args.repeats} interleaved "
          "repeats\n")
    print("| threads | keypoints | full matrix (ms) | fp32 (ms) | bf16 (ms) | fp32 speed-up | bf16 speed-up | matches "
          "| fp32 identical | bf16 identical |")
    print("|---:|---|---:|---:|---:|---:|---:|---:|---|---|")
    threads0 = torch.get_num_threads()
    runs = {
        "full": lambda a, b: match_descriptors_reference(a, b, ratio, mutual),
        "fp32": lambda a, b: match_descriptors(a, b, ratio, mutual, search="fp32"),
        "bf16": lambda a, b: match_descriptors(a, b, ratio, mutual, search="bf16"),
    }
    if torch.cuda.is_available():  # float32 products on the GPU, exact re-scoring on the CPU
        runs["cuda"] = lambda a, b: match_descriptors(a, b, ratio, mutual, search="cuda")
    for threads in args.threads:
        torch.set_num_threads(threads)
        for f0, f1 in pairs.values():
            d0, d1 = f0.descriptors, f1.descriptors
            out = {k: fn(d0, d1) for k, fn in runs.items()}  # warm-up, and the results compared
            times: dict[str, list[float]] = {k: [] for k in runs}
            for _ in range(args.repeats):
                for k, fn in runs.items():
                    t = time.perf_counter()
                    fn(d0, d1)
                    times[k].append(time.perf_counter() - t)
            ms = {k: 1e3 * float(np.median(v)) for k, v in times.items()}
            if "cuda" in ms:
                print(f"cuda search: {ms['cuda']:.0f} ms ({ms['full'] / ms['cuda']:.1f}x), identical: "
                      f"{verdict(out['full'], out['cuda'])}", flush=True)
            print(
                f"| {threads} | {len(d0)} x {len(d1)} | {ms['full']:.0f} | {ms['fp32']:.0f} | {ms['bf16']:.0f} | "
                f"{ms['full'] / ms['fp32']:.1f}x | {ms['full'] / ms['bf16']:.1f}x | {len(out['full'][0])} | "
                f"{verdict(out['full'], out['fp32'])} | {verdict(out['full'], out['bf16'])} |",
                flush=True,
            )
    torch.set_num_threads(threads0)


if __name__ == "__main__":
    main()
