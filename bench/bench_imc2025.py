"""IMC2025 benchmark: scene clustering on the shared dev scenes mixed into one flat folder with distractors.

The dev scenes (``../shared/data/imc/train/<dataset>/<scene>/images``) and, as distractors, the images of
the two-view pair sets (``../shared/data/pairs/*/images``) are copied into one IMC2025 dataset
``WORK/data/train/devmix/<16 hex digits>.<ext>`` (names from a hash of the source path: they reveal
nothing); labels come from ``train_labels.csv`` (distractors: ``outliers``, nan poses) and thresholds
from the ``thresholds`` column of ``train_thresholds.csv``. Then, in one invocation:

* ``ours-whole``: :func:`pipeline.run.runner.run` with ``imc2025.split_components=false`` (the dataset
  mapped as one scene, each model a cluster);
* ``ours-split``: the same with ``imc2025.split_components=true`` (the default) in a copy of ``ours-whole``'s
  work folder, so the dataset's stages up to verification are reused (its time is the extra cost);
* ``one-cluster``: every image in one cluster, with the poses of the largest model of ``ours-whole`` (nan elsewhere);
* ``components``: each connected component of the verified graph (pairs with at least
  ``mapping.min_num_matches`` inliers, components of at least ``imc2025.min_cluster_size`` images) is a
  cluster, every image of it kept; poses from mapping each component (the largest model of the
  ``ours-split`` component run; images it does not register are nan). No SfM decides the clusters.

Each submission is scored with ``pipeline.metrics.evaluate.evaluate(metric="imc2025")``.

    python bench/bench_imc2025.py --json bench_imc2025.json
"""

from __future__ import annotations

import argparse
import csv
import datetime
import hashlib
import json
import logging
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from pipeline.config import load_config  # noqa: E402
from pipeline.imc2025 import OUTLIERS, detect_imc2025  # noqa: E402
from pipeline.imc2025.picture import draw_dataset_graph  # noqa: E402
from pipeline.imc2025.submission import Assigned, write_imc2025_submission  # noqa: E402
from pipeline.io.atomic import write_csv_atomic  # noqa: E402
from pipeline.io.images import list_images  # noqa: E402
from pipeline.io.models import load_models, poses_by_name  # noqa: E402
from pipeline.metrics.evaluate import evaluate  # noqa: E402
from pipeline.run.datasets import verified_components  # noqa: E402
from pipeline.run.runner import run  # noqa: E402
from pipeline.synth import make_scene  # noqa: E402
from pipeline.synth.imc2025 import IMC2025_LABEL_COLUMNS, IMC2025_THRESHOLD_COLUMNS, NAN_ROTATION, NAN_TRANSLATION  # noqa: E402

logger = logging.getLogger("bench_imc2025")

SHARED = REPO.parent / "shared" / "data"
DATASET = "devmix"
METHODS = ("ours-whole", "ours-split", "one-cluster", "components")


def build_dataset(imc_trains: list[Path], pair_sets: Path, root: Path) -> tuple[Path, Path, dict[str, str]]:
    """Copy the scenes of every IMC2023-layout train folder of ``imc_trains`` and the distractors into
    ``root/train/devmix/``; write labels and thresholds.

    Returns the labels and thresholds CSVs and the GT scene of every neutral image name.
    """
    folder = root / "train" / DATASET
    folder.mkdir(parents=True, exist_ok=True)
    labels, scene_of, thresholds, sources, poses = [], {}, [], [], {}
    for imc_train in imc_trains:
        with open(imc_train / "train_labels.csv", newline="") as fh:
            poses.update({r["image_path"]: (r["rotation_matrix"], r["translation_vector"]) for r in csv.DictReader(fh)})
        sources += [(f"{d.name}/{s.name}/images/{p.name}", s.name, p) for d in sorted(imc_train.iterdir()) if d.is_dir()
                    for s in sorted(d.iterdir()) if (s / "images").is_dir() for p in list_images(s / "images")]
        with open(imc_train / "train_thresholds.csv", newline="") as fh:
            thresholds += [[DATASET, r["scene"], r["thresholds"]] for r in csv.DictReader(fh)]
    sources += [(f"pairs/{d.name}/{p.name}", OUTLIERS, p) for d in sorted(pair_sets.iterdir()) if (d / "images").is_dir()
                for p in list_images(d / "images")]
    for key, scene, path in sources:
        name = hashlib.sha1(key.encode()).hexdigest()[:16] + path.suffix.lower()
        shutil.copyfile(path, folder / name)
        R, t = poses[key] if scene != OUTLIERS else (NAN_ROTATION, NAN_TRANSLATION)
        labels.append([DATASET, scene, name, R, t])
        scene_of[name] = scene
    labels_csv, thresholds_csv = root / "train" / "train_labels.csv", root / "train" / "train_thresholds.csv"
    write_csv_atomic(labels_csv, IMC2025_LABEL_COLUMNS, sorted(labels, key=lambda r: (r[1], r[2])))
    write_csv_atomic(thresholds_csv, IMC2025_THRESHOLD_COLUMNS, thresholds)
    counts = {s: sum(v == s for v in scene_of.values()) for s in sorted(set(scene_of.values()))}
    logger.info("devmix: %d images in %s (%s)", len(scene_of), folder, ", ".join(f"{k} {v}" for k, v in counts.items()))
    return labels_csv, thresholds_csv, scene_of


def one_cluster(work: Path, names: list[str]) -> Assigned:
    """Baseline: every image in ``cluster0``, poses of the largest model of the ``ours-whole`` run."""
    models = load_models(work / DATASET / "all" / "sparse")
    poses = poses_by_name(models[0]) if models else {}
    return {(DATASET, n): ("cluster0", poses.get(n)) for n in names}


def components(work: Path, split_work: Path, config: dict) -> Assigned:
    """Connected components of the verified graph as clusters; poses of each component's largest model."""
    _, big = verified_components(work / DATASET / "all", config)
    out: Assigned = {}
    for k, comp in enumerate(big):  # the same order and numbering as the split run's component<k>
        models = load_models(split_work / DATASET / f"component{k}" / "sparse")
        poses = poses_by_name(models[0]) if models else {}
        out.update({(DATASET, n): (f"cluster{k}", poses.get(n)) for n in comp})
    return out


def composition(submission: Path, scene_of: dict[str, str]) -> str:
    """Each cluster's GT make-up, e.g. ``cluster0: fountain-P11 11; outliers: ...``."""
    groups: dict[str, dict[str, int]] = {}
    with open(submission, newline="") as fh:
        for r in csv.DictReader(fh):
            g = groups.setdefault(r["scene"], {})
            g[scene_of[r["image"]]] = g.get(scene_of[r["image"]], 0) + 1
    return "; ".join(f"{c}: " + ", ".join(f"{s} {n}" for s, n in sorted(v.items())) for c, v in sorted(groups.items()))


def build_parser() -> argparse.ArgumentParser:
    """The benchmark's options."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--imc", type=Path, default=SHARED / "imc" / "train", help="IMC2023-layout train folder (dev scenes)")
    p.add_argument("--pairs", type=Path, default=SHARED / "pairs", help="pair sets whose images are the distractors")
    p.add_argument("--turntables", action="store_true",
                   help="also mix in two rendered turntable scenes (pipeline.synth.turntable): a 48-view ring and a "
                        "sparse 16-view ring of a low-texture object on a dark background")
    p.add_argument("--hard-ring", action="store_true",
                   help="also mix in a sparse 16-view ring rendered with the hard look (pipeline.synth.render: darker, "
                        "a sheen on every face, cast shadows, JPEG), as real plaster objects look")
    p.add_argument("--work", type=Path, default=None, help="work folder (default: a temporary one, removed)")
    p.add_argument("--config", default="configs/fast_cpu.yaml", help="config (default: SIFT at 1024 px, 4000 keypoints)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--json", type=Path, help="write everything as JSON")
    p.add_argument("--picture", type=Path, help="write the match graph coloured by ours-split's clusters as this PNG")
    return p


def main(argv: list[str] | None = None) -> int:
    """Build the mixed dataset, run every method, print the table."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    work = args.work.resolve() if args.work else Path(tempfile.mkdtemp(prefix="bench_imc2025_"))
    started = time.perf_counter()
    trains = [args.imc]
    if args.turntables:
        for k, n in enumerate((48, 16)):
            make_scene(work / "turntables", n_images=n, seed=k, dataset="turntable", scene=f"turntable{n}",
                       layout="turntable")
        trains.append(work / "turntables" / "train")
    if args.hard_ring:
        make_scene(work / "hard", n_images=16, seed=2, dataset="hard", scene="hard-ring16", layout="turntable",
                   look="hard")
        trains.append(work / "hard" / "train")
    labels_csv, thresholds_csv, scene_of = build_dataset(trains, args.pairs, work / "data")
    config = load_config(args.config, ["matcher.name=sift", *args.overrides, "imc2025.split_components=false"])
    split_config = load_config(args.config, ["matcher.name=sift", *args.overrides, "imc2025.split_components=true"])
    rows = detect_imc2025(work / "data").rows
    seconds: dict[str, float] = {}
    subs = {m: work / f"submission-{m}.csv" for m in METHODS}

    t0 = time.perf_counter()
    run(work / "data", subs["ours-whole"], config, work / "ours-whole", fresh=True)
    seconds["ours-whole"] = time.perf_counter() - t0
    if (work / "ours-split").exists():
        shutil.rmtree(work / "ours-split")
    shutil.copytree(work / "ours-whole", work / "ours-split")
    t0 = time.perf_counter()
    run(work / "data", subs["ours-split"], split_config, work / "ours-split")
    seconds["ours-split"] = time.perf_counter() - t0
    for method, assigned in (("one-cluster", one_cluster(work / "ours-whole", sorted(scene_of))),
                             ("components", components(work / "ours-whole", work / "ours-split", config))):
        write_imc2025_submission(subs[method], rows, assigned)

    results = {}
    for method in METHODS:
        r = evaluate(labels_csv, thresholds_csv, subs[method], metric="imc2025")
        results[method] = {"score": r["datasets"][DATASET], "maa": r["maa"][DATASET],
                           "clusterness": r["clusterness"][DATASET], "scene_maa": r["scenes"],
                           "seconds": round(seconds.get(method, 0.0), 1),
                           "clusters": composition(subs[method], scene_of)}
    lines = ["| method | IMC2025 score | mAA | clusterness | time | clusters (GT make-up) |",
             "|---|---:|---:|---:|---:|---|"]
    for method, r in results.items():
        time_s = f"{r['seconds']:.1f} s" if method in seconds else "(from the runs above)"
        lines.append(f"| {method} | {100 * r['score']:.2f} | {r['maa']:.4f} | {r['clusterness']:.4f} | {time_s} | "
                     f"{r['clusters']} |")
    scenes = [k.split("/", 1)[1] for k in results["ours-whole"]["scene_maa"]]
    lines += ["", "| method (mAA of the GT scene's cluster) | " + " | ".join(scenes) + " |", "|---|" + "---:|" * len(scenes)]
    lines += [f"| {m} | " + " | ".join(f"{v:.4f}" for v in r["scene_maa"].values()) + " |" for m, r in results.items()]
    table = "\n".join(lines)
    print(table)
    if args.picture:
        with open(subs["ours-split"], newline="") as fh:
            ours = {r["image"]: r["scene"] for r in csv.DictReader(fh)}
        draw_dataset_graph(work / "ours-split" / DATASET, ours, args.picture)
    if args.json:
        payload = {"date": datetime.date.today().isoformat(), "wall_s": round(time.perf_counter() - started, 1),
                   "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "loadavg": os.getloadavg()},
                   "config": args.config, "overrides": args.overrides, "results": results, "markdown": table}
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(payload, indent=1))
        logger.info("wrote %s", args.json)
    if args.work is None:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
