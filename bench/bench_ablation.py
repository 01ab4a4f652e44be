"""Ablation of the accuracy switches, per scene, with a leave-one-scene-out choice that cannot fit three scenes.

Scenes: every scene of the shared dev folder (real) and harder synthetic scenes the project renders
itself (``--synthetic``: low texture, views rotated 90/180/270 degrees, two cameras of different focal
length, a 48-view ring, a wide-baseline arc, an arc with a 180 degree gap between its halves, the
principal point 3% / 2% off the centre with a wide and with a 2.5x narrower field of view). Each
scene has one work folder shared by every variant, so matching runs once per scene and the variants
differ only in the stages after it (verification, database, mapping); the time column is the scene's total for that variant (cached
stages count as ~0 s, so matching time appears only in the first variant).

Variants (``VARIANTS``): ``base`` (the first defaults: per-image cameras, one mapping attempt, no
model merging, no relaxed pass, threshold in original pixels, principal points at the centre) and each
switch on its own (principal-point refinement on top of camera grouping, the only cameras it acts on),
then ``all`` (every switch); and the round-4 options that add matches per pair or verify over several
draws (``MORE_MATCHES``: a second working size, covisible crops, guided matching, COLMAP's SIFT with and
without affine shapes and domain-size pooling, five MAGSAC draws), best run with ``--base defaults``.
Leave-one-scene-out: for each real scene, the variant with the best mean over the *other* real scenes
(IMC2023 + IMC2024 averaged) is chosen and its score on the held-out scene reported.

    python bench/bench_ablation.py --json ablation.json                # real dev scenes + synthetic
    python bench/bench_ablation.py --no-synthetic --variants base cameras_auto
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from pipeline.config import load_config  # noqa: E402
from pipeline.metrics.evaluate import evaluate  # noqa: E402
from pipeline.run.runner import run  # noqa: E402
from pipeline.synth import make_scene  # noqa: E402

logger = logging.getLogger("bench_ablation")

DEFAULT_TRAIN = REPO.parent / "shared" / "data" / "imc" / "train"
BASE = ["cameras.mode=per_image", "cameras.fallback_per_image=false", "mapping.attempts=1",
        "mapping.relaxed_pass=false", "mapping.final_ba=false", "verification.scale_threshold=false",
        "mapping.merge_models=false", "mapping.principal_point.mode=centre"]
SWITCHES = {
    "cameras_auto": ["cameras.mode=auto"],
    "cameras_auto_fallback": ["cameras.mode=auto", "cameras.fallback_per_image=true"],
    # principal-point refinement acts on shared cameras only, so it is measured on top of the line above
    "cameras_auto_fallback_pp": ["cameras.mode=auto", "cameras.fallback_per_image=true",
                                 "mapping.principal_point.mode=where_determined"],
    "attempts3": ["mapping.attempts=3"],
    "merge_models": ["mapping.merge_models=true"],
    "relaxed_pass": ["mapping.relaxed_pass=true"],
    "final_ba": ["mapping.final_ba=true"],
    "scale_threshold": ["verification.scale_threshold=true"],
    # round 3: more evidence on low-texture objects, and the models a weak link splits put together again
    "clahe2": ["matcher.sift.clahe=2.0"],
    "clahe4": ["matcher.sift.clahe=4.0"],
    "robust_mapping": ["mapping.merge_models=true", "mapping.relaxed_pass=true", "mapping.final_ba=true"],
    "clahe4_robust_mapping": ["matcher.sift.clahe=4.0", "mapping.merge_models=true", "mapping.relaxed_pass=true",
                              "mapping.final_ba=true"],
}
# round 4 (wide-baseline objects): more matches per pair and a verification that does not hang on one draw;
# measured on today's defaults (--base defaults), so not part of "all"
MORE_MATCHES = {
    "second_size1280": ["matcher.second_size=1280"],
    "crops": ["matcher.crops=true"],
    "guided": ["matcher.sift.guided=true"],
    "colmap_sift": ["matcher.sift.backend=colmap"],
    "colmap_sift_affine_dsp": ["matcher.sift.backend=colmap", "matcher.sift.affine_shape=true",
                               "matcher.sift.domain_size_pooling=true"],
    "draws5": ["verification.draws=5"],
}
VARIANTS = {"base": [], **SWITCHES, "all": sorted({o for v in SWITCHES.values() if "matcher.sift.clahe=2.0" not in v
                                                   for o in v}), **MORE_MATCHES}
# Synthetic scenes: (scene name, make_scene keyword arguments).
SYNTHETIC = {
    "low-texture": {"n_images": 12, "texture": "low"},
    "rotated": {"n_images": 12, "rotate_views": 0.25},
    "two-cameras": {"n_images": 12, "cameras": 2},
    "ring48": {"n_images": 48},
    "wide-baseline": {"n_images": 10, "wide_baseline": True},
    "arc-gap": {"n_images": 12, "gap_deg": 180.0},
    "off-centre": {"n_images": 12, "principal_offset": (0.03, -0.02)},
    "off-centre-narrow": {"n_images": 12, "principal_offset": (0.03, -0.02), "focal_scale": 2.5},
    # a plaster object on a dark background, the lamp turning with the camera (pipeline.synth.turntable)
    "turntable48": {"n_images": 48, "layout": "turntable"},
    "turntable16": {"n_images": 16, "layout": "turntable"},
    # the same rings rendered as real plaster captures look (pipeline.synth.render HARD_*): they fail as the real
    # sparse ring does (few keypoints on the object, shading that changes with the view, cast shadows, JPEG)
    "hard-ring16": {"n_images": 16, "layout": "turntable", "look": "hard"},
    "hard-ring24": {"n_images": 24, "layout": "turntable", "look": "hard"},
}


def make_root(train: Path | None, synthetic: bool, where: Path, only: list[str] | None = None
              ) -> tuple[Path, dict[str, Path]]:
    """An IMC2023-layout root holding the real scenes (symlinked) and the synthetic ones; label files per dataset."""
    root = where / "data"
    (root / "train").mkdir(parents=True)
    labels: dict[str, Path] = {}
    if train is not None:
        for dataset in sorted(p for p in train.iterdir() if p.is_dir()):
            (root / "train" / dataset.name).symlink_to(dataset)
            labels[dataset.name] = train
    if synthetic:
        synth_root = where / "synthetic"
        for k, (name, kwargs) in enumerate(SYNTHETIC.items()):
            if only is not None and name not in only:
                continue  # the seed stays k: a scene renders the same with or without the others
            make_scene(synth_root, seed=k, dataset="synthetic", scene=name, **kwargs)
        (root / "train" / "synthetic").symlink_to(synth_root / "train" / "synthetic")
        labels["synthetic"] = synth_root / "train"
    return root, labels


def score_run(out: Path, labels: dict[str, Path], keys: list[str]) -> dict[str, dict[str, float]]:
    """Per scene: IMC2023 and IMC2024 mAA of the submission ``out``."""
    scores: dict[str, dict[str, float]] = {k: {} for k in keys}
    for folder in sorted(set(labels.values())):
        for metric in ("imc2023", "imc2024"):
            result = evaluate(folder / "train_labels.csv", folder / "train_thresholds.csv", out, metric=metric,
                              allow_missing=True)
            for key, value in result["scenes"].items():
                if key in scores:
                    scores[key][metric] = float(value)
    return scores


def _mean_both(rows: dict[str, dict], keys: list[str]) -> float:
    """Mean of IMC2023 and IMC2024 over ``keys``."""
    return sum(rows[k]["imc2023"] + rows[k]["imc2024"] for k in keys) / (2 * len(keys))


def leave_one_out(table: dict[str, dict[str, dict]], real: list[str]) -> list[tuple[str, str, float, float]]:
    """For each real scene: the variant best on the other real scenes, and its held-out scores."""
    out = []
    for held in real:
        others = [k for k in real if k != held]
        chosen = max(table, key=lambda v, ks=others: (round(_mean_both(table[v], ks), 6), v == "all"))
        out.append((held, chosen, table[chosen][held]["imc2023"], table[chosen][held]["imc2024"]))
    return out


def main(argv: list[str] | None = None) -> int:
    """Run every variant on every scene and print the tables."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, default=DEFAULT_TRAIN, help="IMC2023-layout train folder with labels")
    p.add_argument("--no-real", action="store_true", help="skip the real scenes")
    p.add_argument("--no-synthetic", action="store_true", help="skip the synthetic scenes")
    p.add_argument("--synthetic-scenes", nargs="+", choices=list(SYNTHETIC), default=None, metavar="NAME",
                   help="only these synthetic scenes (default: all of SYNTHETIC)")
    p.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=list(VARIANTS))
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="extra override for every variant (e.g. matcher.name=sift, the default here)")
    p.add_argument("--base", choices=["first", "defaults"], default="first",
                   help="what each variant starts from: the first defaults (BASE) or today's configs/default.yaml")
    p.add_argument("--work", type=Path, default=None)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_ablation_"))
    root, labels = make_root(None if args.no_real else args.data.resolve(), not args.no_synthetic, work,
                             args.synthetic_scenes)
    table: dict[str, dict[str, dict]] = {}
    for variant in args.variants:
        base = BASE if args.base == "first" else []
        config = load_config(None, ["matcher.name=sift", *base, *VARIANTS[variant], *args.overrides])
        out = work / f"submission-{variant}.csv"
        t0 = time.perf_counter()
        summary = run(root, out, config, work=work / "stages", split="train")
        logger.info("variant %s done in %.1fs", variant, time.perf_counter() - t0)
        keys = [s.key for s in summary.scenes]
        scores = score_run(out, labels, keys)
        table[variant] = {s.key: {**scores[s.key], "registered": s.registered, "images": s.images,
                                  "time": round(sum(s.times.values()), 1)} for s in summary.scenes}
    keys = list(next(iter(table.values())))
    real = [k for k in keys if not k.startswith("synthetic/")]
    lines = ["| scene | variant | mAA IMC2023 | mAA IMC2024 | registered | time (s) |", "|---|---|---:|---:|---:|---:|"]
    for key in keys:
        for variant in table:
            r = table[variant][key]
            lines.append(f"| {key} | {variant} | {r['imc2023']:.3f} | {r['imc2024']:.3f} | {r['registered']}/{r['images']} | "
                         f"{r['time']:.1f} |")
    lines += ["", "| variant | mean IMC2023 (real) | mean IMC2024 (real) | mean IMC2023 (synthetic) | mean IMC2024 (synthetic) |",
              "|---|---:|---:|---:|---:|"]
    synth = [k for k in keys if k.startswith("synthetic/")]

    def mean(variant: str, ks: list[str], metric: str) -> str:
        return f"{sum(table[variant][k][metric] for k in ks) / len(ks):.3f}" if ks else "-"

    for variant in table:
        lines.append(f"| {variant} | {mean(variant, real, 'imc2023')} | {mean(variant, real, 'imc2024')} | "
                     f"{mean(variant, synth, 'imc2023')} | {mean(variant, synth, 'imc2024')} |")
    if len(real) >= 2:
        lines += ["", "Leave-one-scene-out (variant chosen on the other real scenes):", "",
                  "| held-out scene | chosen variant | mAA IMC2023 | mAA IMC2024 |", "|---|---|---:|---:|"]
        lines += [f"| {h} | {v} | {a:.3f} | {b:.3f} |" for h, v, a, b in leave_one_out(table, real)]
    text = "\n".join(lines)
    print(text)
    if args.json:
        args.json.write_text(json.dumps({"table": table, "markdown": text}, indent=1))
    if args.work is None:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
