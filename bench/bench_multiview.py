"""Multi-view benchmark: our pipeline (SIFT, TopicFM) against COLMAP's own pipeline on IMC scenes.

For every scene of an IMC2023-layout ``train`` folder, in one invocation:

* ``ours-sift``: ``pipeline.run.scene.run`` with ``configs/default.yaml`` and ``matcher.name=sift``
  (RootSIFT, longest side 1600 px, 8000 keypoints, ratio 0.85 + mutual NN, our MAGSAC verification
  and pycolmap incremental mapping as configured there).
* ``ours-topicfm``: the same with ``matcher.name=topicfm`` when ``--topicfm-weights`` names an
  existing file; otherwise the row says "weights not available" (the pipeline would silently fall
  back to SIFT, which would be mislabelled here).
* ``colmap`` (one camera per scene, ``CameraMode.SINGLE``) and ``colmap-auto`` (COLMAP's default
  ``CameraMode.AUTO``): COLMAP through pycolmap with its defaults: ``extract_features`` (CPU SIFT),
  ``match_exhaustive`` (matching + COLMAP's geometric verification), ``incremental_mapping`` with
  defaults except ``min_model_size=3``, a fixed ``random_seed`` and ``num_threads``. Its largest model
  becomes an IMC submission (unregistered images: R = identity, t = 0).

Each method's submission is scored with ``pipeline.metrics.evaluate.evaluate`` (IMC2023 and IMC2024 mAA,
``allow_missing=True``). Markdown tables go to stdout, everything to ``--json``.

    python bench/bench_multiview.py --json bench/results_multiview.json
    python bench/bench_multiview.py --scenes strecha/herzjesu-P8 --methods colmap
"""

from __future__ import annotations

import argparse
import datetime
import json
import logging
import os
import platform
import shutil
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from pipeline.config import load_config  # noqa: E402
from pipeline.io.models import best_model, poses_by_name  # noqa: E402
from pipeline.layout import SceneInput, detect_layout  # noqa: E402
from pipeline.metrics.evaluate import evaluate  # noqa: E402
from pipeline.outputs.submission import Pose, write_submission  # noqa: E402
from pipeline.run.scene import STAGES  # noqa: E402

logger = logging.getLogger("bench_multiview")

DEFAULT_TRAIN = REPO.parent / "shared" / "data" / "imc" / "train"
METHODS = ("ours-sift", "ours-topicfm", "colmap", "colmap-auto")
COLMAP_CAMERA_MODES = {"colmap": "SINGLE", "colmap-auto": "AUTO"}  # one camera per scene; COLMAP's automatic grouping
COLMAP_STAGES = ("extract", "match+verify", "mapping")


@dataclass
class MethodResult:
    """One (method, scene) cell of the benchmark."""

    method: str
    scene: str
    images: int = 0
    registered: int = 0
    maa_imc2023: float | None = None
    maa_imc2024: float | None = None
    times: dict[str, float] = field(default_factory=dict)
    total_s: float = 0.0
    note: str = ""


# --------------------------------------------------------------------------- COLMAP baseline


def colmap_scene(scene: SceneInput, work: Path, seed: int = 0, num_threads: int = 2,
                 camera_mode: str = "SINGLE") -> tuple[dict[str, Pose], dict[str, float], str]:
    """Run COLMAP's default pipeline on one scene in ``work`` with ``pycolmap.CameraMode[camera_mode]``;
    return (poses by name, stage times, note)."""
    import pycolmap

    if work.exists():
        shutil.rmtree(work)
    (work / "sparse").mkdir(parents=True)
    db = work / "database.db"
    times: dict[str, float] = {}
    pycolmap.set_random_seed(seed)
    pycolmap.logging.minloglevel = 1  # warnings and errors only

    t0 = time.perf_counter()
    # Defaults but the camera mode: SIMPLE_RADIAL, FeatureExtractionOptions() (SIFT, 8192 features,
    # RootSIFT-style L1_ROOT normalisation, num_threads=-1 = all cores); CPU device. SINGLE is one camera
    # per scene (as COLMAP users run one capture); AUTO is COLMAP's default (EXIF/size-based grouping).
    pycolmap.extract_features(db, scene.image_dir, image_names=scene.names, camera_mode=getattr(pycolmap.CameraMode, camera_mode),
                              device=pycolmap.Device.cpu)
    times["extract"] = round(time.perf_counter() - t0, 3)

    t0 = time.perf_counter()
    # Defaults: brute-force SIFT matching (ratio 0.8, cross-check) and TwoViewGeometryOptions(), except
    # a fixed RANSAC seed (the default -1 makes verification, and so the whole result, vary run to run).
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = seed
    pycolmap.match_exhaustive(db, verification_options=verification, device=pycolmap.Device.cpu)
    times["match+verify"] = round(time.perf_counter() - t0, 3)

    t0 = time.perf_counter()
    options = pycolmap.IncrementalPipelineOptions(min_model_size=3, random_seed=seed, num_threads=num_threads)
    options.mapper.random_seed = seed  # the nested options keep -1 unless set
    options.mapper.num_threads = num_threads
    models = pycolmap.incremental_mapping(db, scene.image_dir, work / "sparse", options)
    times["mapping"] = round(time.perf_counter() - t0, 3)

    with pycolmap.Database.open(str(db)) as database:
        verified = database.num_verified_image_pairs()
    best = best_model(models)
    if best is None:
        return {}, times, f"no model ({verified} verified pairs)"
    poses = poses_by_name(models[best])
    note = f"{len(models)} model(s), {verified} verified pairs"
    return poses, times, note


def run_colmap(layout, work: Path, seed: int, num_threads: int,
               method: str = "colmap") -> tuple[dict[tuple[str, str, str], Pose], list[MethodResult]]:
    """COLMAP baseline (``method``: colmap = one camera per scene, colmap-auto = automatic cameras) over ``layout``."""
    poses: dict[tuple[str, str, str], Pose] = {}
    results = []
    for scene in layout.scenes:
        logger.info("colmap: %s (%d images)", scene.key, len(scene.names))
        res = MethodResult(method, scene.key, images=len(scene.names))
        t0 = time.perf_counter()
        try:
            scene_poses, res.times, res.note = colmap_scene(scene, work / scene.dataset / scene.scene, seed, num_threads,
                                                            COLMAP_CAMERA_MODES[method])
        except Exception as exc:  # a failed scene must not cost the others their rows
            logger.exception("colmap failed on %s", scene.key)
            scene_poses, res.note = {}, f"error: {type(exc).__name__}: {exc}"
        res.total_s = round(time.perf_counter() - t0, 3)
        res.registered = len(scene_poses)
        for name, pose in scene_poses.items():
            poses[(scene.dataset, scene.scene, name)] = pose
        logger.info("colmap: %s %d/%d registered, %s", scene.key, res.registered, res.images, res.times)
        results.append(res)
    return poses, results


# --------------------------------------------------------------------------- our pipeline


def run_ours(method: str, root: Path, layout, scenes: list[str] | None, out: Path, work: Path,
             config_path: Path, overrides: list[str]) -> tuple[list[MethodResult], dict]:
    """Our pipeline over every scene (one ``run`` call); one result per scene, and the config used."""
    from pipeline.run.runner import run

    config = load_config(str(config_path), overrides)
    t0 = time.perf_counter()
    summary = run(root, out, config, work=work, scenes=scenes, split="train")
    logger.info("%s: done in %.1fs", method, time.perf_counter() - t0)
    results = []
    for s in summary.scenes:
        res = MethodResult(method, s.key, images=s.images, registered=s.registered, times=dict(s.times),
                           total_s=round(sum(s.times.values()), 3))
        notes = [f"{s.pairs_verified}/{s.pairs} verified pairs", f"{s.models} model(s)"]
        if s.error:
            notes.append(f"error: {s.error}")
        if summary.matcher_fallback:
            notes.append(f"FALLBACK: {summary.matcher_fallback}")
        res.note = ", ".join(notes)
        results.append(res)
    return results, config


# --------------------------------------------------------------------------- scoring and tables


def score(results: list[MethodResult], train: Path, submission: Path) -> dict[str, float]:
    """Fill in the mAA of each result from ``submission``; return the mean per metric.

    Only the labels of the scenes in ``results`` are scored: with ``allow_missing=True`` a labelled
    scene absent from the submission still counts (every image at the identity fallback, score 0)
    and would drag the mean down when ``--scenes`` selects a subset.
    """
    import pandas as pd

    labels = pd.read_csv(train / "train_labels.csv", dtype=str, keep_default_na=False)
    keys = {r.scene for r in results}
    labels = labels[(labels["dataset"] + "/" + labels["scene"]).isin(keys)].reset_index(drop=True)
    means = {}
    for metric in ("imc2023", "imc2024"):
        out = evaluate(labels, train / "train_thresholds.csv", submission, metric=metric, allow_missing=True)
        for r in results:
            if r.scene in out["scenes"]:
                setattr(r, f"maa_{metric}", float(out["scenes"][r.scene]))
        means[metric] = float(out["mean"])
    return means


def _fmt(v: float | None) -> str:
    return "-" if v is None else f"{v:.3f}"


def markdown_tables(results: list[MethodResult], means: dict[str, dict[str, float]]) -> str:
    """Summary table, mean table and per-stage time tables in Markdown."""
    lines = ["| scene | method | mAA IMC2023 | mAA IMC2024 | registered | total time | notes |",
             "|---|---|---|---|---|---|---|"]
    for r in sorted(results, key=lambda r: (r.scene, METHODS.index(r.method))):
        reg = f"{r.registered}/{r.images}" if r.times else "-"
        total = f"{r.total_s:.1f}s" if r.times else "-"
        lines.append(f"| {r.scene} | {r.method} | {_fmt(r.maa_imc2023)} | {_fmt(r.maa_imc2024)} | {reg} | {total} | {r.note} |")
    lines += ["", "| method | mean mAA IMC2023 | mean mAA IMC2024 |", "|---|---|---|"]
    for method in METHODS:
        if method in means:
            m = means[method]
            lines.append(f"| {method} | {_fmt(m.get('imc2023'))} | {_fmt(m.get('imc2024'))} |")
    for title, methods, stages in (("our pipeline", ("ours-sift", "ours-topicfm"), STAGES),
                                   ("COLMAP", ("colmap", "colmap-auto"), COLMAP_STAGES)):
        rows = [r for r in results if r.method in methods and r.times]
        if not rows:
            continue
        lines += ["", f"Stage wall times, {title} (seconds):", "",
                  "| scene | method | " + " | ".join(stages) + " | total |",
                  "|---|---|" + "---|" * (len(stages) + 1)]
        for r in sorted(rows, key=lambda r: (r.scene, r.method)):
            cells = " | ".join(f"{r.times[s]:.1f}" if s in r.times else "-" for s in stages)
            lines.append(f"| {r.scene} | {r.method} | {cells} | {r.total_s:.1f} |")
    return "\n".join(lines)


# --------------------------------------------------------------------------- main


def make_root(train: Path, where: Path) -> Path:
    """A competition root with ``train`` -> ``train`` (our pipeline wants the root, not the split)."""
    root = where / "data"
    root.mkdir(parents=True, exist_ok=True)
    link = root / "train"
    if not link.exists():
        link.symlink_to(train.resolve())
    return root


def build_parser() -> argparse.ArgumentParser:
    """Command-line options."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, default=DEFAULT_TRAIN, help=f"IMC2023-layout train folder (default {DEFAULT_TRAIN})")
    p.add_argument("--scenes", nargs="+", metavar="DATASET/SCENE", help="only these scenes (default: all)")
    p.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    p.add_argument("--config", type=Path, default=REPO / "configs" / "default.yaml", help="config for our pipeline")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="extra override for our pipeline (repeatable)")
    p.add_argument("--topicfm-weights", type=Path, default=None, help="TopicFM checkpoint; TopicFM runs only if it exists")
    p.add_argument("--work", type=Path, default=None, help="fresh work folder (default: a new temp folder)")
    p.add_argument("--keep-work", action="store_true", help="keep the temp work folder")
    p.add_argument("--json", type=Path, default=None, help="write all results here")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--num-threads", type=int, default=2, help="COLMAP mapping threads")
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print the tables."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    train = args.data.resolve()
    if args.work is None:
        work = Path(tempfile.mkdtemp(prefix="bench_multiview_"))
    else:
        work = args.work.resolve()
        if work.exists() and any(work.iterdir()):
            logger.error("--work %s is not empty: cached stages would make the timings meaningless", work)
            return 2
        work.mkdir(parents=True, exist_ok=True)
    logger.info("work folder: %s", work)
    root = make_root(train, work)
    layout = detect_layout(root, split="train", scenes=args.scenes)
    logger.info("%s", layout.describe())

    results: list[MethodResult] = []
    means: dict[str, dict[str, float]] = {}
    configs: dict[str, dict] = {}  # the resolved config of each of our runs (recorded in the JSON)
    started = time.perf_counter()
    for method in args.methods:
        submission = work / f"submission-{method}.csv"
        if method == "ours-topicfm":
            weights = args.topicfm_weights
            if weights is None or not weights.is_file():
                why = "weights not available" + (f" ({weights} missing)" if weights else " (no --topicfm-weights)")
                logger.warning("ours-topicfm: %s", why)
                results += [MethodResult(method, s.key, images=len(s.names), note=why) for s in layout.scenes]
                continue
            overrides = ["matcher.name=topicfm", f"matcher.topicfm.weights={weights.resolve()}", *args.overrides]
            method_results, configs[method] = run_ours(method, root, layout, args.scenes, submission, work / method,
                                                       args.config, overrides)
        elif method == "ours-sift":
            overrides = ["matcher.name=sift", f"run.seed={args.seed}", *args.overrides]
            method_results, configs[method] = run_ours(method, root, layout, args.scenes, submission, work / method,
                                                       args.config, overrides)
        else:
            poses, method_results = run_colmap(layout, work / method, args.seed, args.num_threads, method)
            write_submission(submission, layout.rows, poses)
        means[method] = score(method_results, train, submission)
        results += method_results

    table = markdown_tables(results, means)
    print(table)
    if args.json:
        import pycolmap

        payload = {
            "date": datetime.date.today().isoformat(),
            "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                        "pycolmap": pycolmap.__version__, "loadavg": os.getloadavg()},
            "data": str(train),
            "config": str(args.config),
            "overrides": args.overrides,
            "seed": args.seed,
            "wall_s": round(time.perf_counter() - started, 1),
            "our_configs": configs,
            "means": means,
            "results": [asdict(r) for r in results],
            "markdown": table,
        }
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(payload, indent=1))
        logger.info("wrote %s", args.json)
    if args.work is None and not args.keep_work:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
