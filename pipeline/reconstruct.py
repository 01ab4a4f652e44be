"""The reconstruction pipeline, scene by scene: IMC data or a folder of images in, COLMAP models and
an IMC submission out.

Per scene, in ``WORK/<dataset>/<scene>/``: ``images.json`` -> ``pairs.txt`` -> ``matches-<matcher>-<hash>.h5``
-> ``keypoints.h5`` -> ``verified.h5`` -> ``database.db`` -> ``sparse/<k>/``, each skipped when it is
already complete for the same settings. The submission is rewritten (atomically) after every scene,
so an interrupted run always leaves a valid file with every expected row.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import random
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path
from collections.abc import Callable, Iterator

import numpy as np

from pipeline import stages
from pipeline.atomic import write_text_atomic
from pipeline.config import ConfigError, config_hash, load_config, save_config
from pipeline.database import CameraPrior, write_database
from pipeline.images import ImageError, exif_focal_pixels, image_size
from pipeline.keypoints import merge_matches, read_all_merged_matches, read_keypoints
from pipeline.layout import DataLayout, LayoutError, SceneInput, detect_layout
from pipeline.mapping import best_model, load_models, poses_by_name, run_mapping
from pipeline.match_pairs import match_pairs
from pipeline.matchers import load_matcher
from pipeline.matchers.base import Matcher
from pipeline.pairs import pairs_signature, read_pairs, select_pairs, write_pairs
from pipeline.submission import Pose, write_submission
from pipeline.verification import read_verified, verify_pairs

logger = logging.getLogger(__name__)

STAGES = ("images", "pairs", "matches", "keypoints", "verification", "database", "mapping")


@dataclass
class SceneResult:
    """What happened to one scene: counts, per-stage time and status, registered poses, problems."""

    key: str
    images: int = 0
    valid_images: int = 0
    pairs: int = 0
    pairs_matched: int = 0
    pairs_verified: int = 0
    registered: int = 0
    models: int = 0
    best_model: int | None = None
    model_dir: str | None = None  # the COLMAP model of the result: WORK/<dataset>/<scene>/sparse/<best>
    times: dict[str, float] = field(default_factory=dict)
    status: dict[str, str] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)
    error: str | None = None
    poses: dict[str, Pose] = field(default_factory=dict, repr=False)

    def to_json(self) -> dict:
        """A JSON-serialisable summary (without the poses)."""
        d = asdict(self)
        d.pop("poses")
        return d


class MatcherProvider:
    """Builds the configured matcher on first use (and again only when the matcher settings change),
    falling back to SIFT with one loud warning when TopicFM weights are missing."""

    def __init__(self, config: dict) -> None:
        self.config = config
        self._matcher: Matcher | None = None
        self._key: str | None = None
        self.fallback: str | None = None

    @property
    def name(self) -> str:
        """Name of the matcher in use (the configured one before the first ``get``)."""
        return self._matcher.name if self._matcher is not None else self.config["matcher"]["name"]

    def get(self, config: dict | None = None) -> Matcher:
        """The matcher for ``config`` (default: the run's config)."""
        conf = (config or self.config)["matcher"]
        key = config_hash(conf["name"], conf.get(conf["name"]), conf["sift"])  # only what the matcher reads
        if self._matcher is None or key != self._key:
            self._matcher, self._key = self._build(conf), key
        return self._matcher

    def _build(self, conf: dict) -> Matcher:
        name = conf["name"]
        if name == "topicfm":
            tconf = dict(conf["topicfm"])
            weights = Path(str(tconf.get("weights") or ""))
            if not weights.is_file():
                message = (
                    f"TopicFM weights not found at '{weights}' (config key matcher.topicfm.weights): "
                    "falling back to SIFT"
                )
                if self.fallback != message:
                    self.fallback = message
                    logger.warning("!" * 80)
                    logger.warning("!!! %s", message)
                    logger.warning("!!! put topicfm_fast.ckpt / topicfm_plus.ckpt there or pass --set matcher.topicfm.weights=PATH")
                    logger.warning("!" * 80)
                return load_matcher("sift", **conf["sift"])
            return load_matcher("topicfm", **tconf)  # resolves device "auto" itself
        return load_matcher(name, **conf.get(name, {}))


@contextlib.contextmanager
def _timed(result: SceneResult, stage: str) -> Iterator[None]:
    """Add the elapsed time of the ``with`` block to ``result.times[stage]``."""
    t0 = time.perf_counter()
    try:
        yield
    finally:
        result.times[stage] = round(result.times.get(stage, 0.0) + time.perf_counter() - t0, 3)


def _image_priors(scene: SceneInput, conf: dict, result: SceneResult) -> dict[str, CameraPrior]:
    priors = {}
    for name in scene.names:
        path = scene.image_dir / name
        try:
            w, h = image_size(path)
        except ImageError as exc:
            result.problems.append(str(exc))
            logger.error("%s: %s", scene.key, exc)
            continue
        focal = exif_focal_pixels(path, w, h)
        priors[name] = CameraPrior(w, h, focal or float(conf["focal_prior"]) * max(w, h), focal is not None)
    return priors


def reconstruct_scene(scene: SceneInput, work: Path, config: dict, matchers: MatcherProvider, stop_after: str | None = None) -> SceneResult:
    """Run every stage of one scene in ``work`` (resuming from what is cached); never raises for bad input."""
    result = SceneResult(scene.key, images=len(scene.names), problems=list(scene.problems))
    for p in scene.problems:
        logger.error("%s: %s", scene.key, p)
    if not scene.image_dir.is_dir() or not scene.names:
        return result
    work.mkdir(parents=True, exist_ok=True)

    with _timed(result, "images"):
        priors = _image_priors(scene, config["cameras"], result)
        write_text_atomic(work / "images.json", json.dumps({n: asdict(p) for n, p in priors.items()}, indent=1, sort_keys=True))
    result.valid_images = len(priors)
    names = sorted(priors)
    if len(names) < 2:
        msg = f"{scene.image_dir}: {len(names)} usable image(s); at least 2 are needed to reconstruct"
        result.problems.append(msg)
        logger.error("%s: %s", scene.key, msg)
        return result
    if stop_after == "images":
        return result

    # Pairs
    pairs_path = work / "pairs.txt"
    pairs_key = config_hash(names, pairs_signature(config["pairs"], config["matcher"]))

    def compute_pairs() -> dict:
        pairs, counts = select_pairs(scene.image_dir, names, config["pairs"], config["matcher"])
        write_pairs(pairs_path, pairs)
        return {"counts": counts}

    with _timed(result, "pairs"):
        result.status["pairs"] = stages.run_stage(pairs_path, pairs_key, compute_pairs)
        pairs = read_pairs(pairs_path)
    result.pairs = len(pairs)
    if stop_after == "pairs":
        return result

    # Matches (resumable pair by pair inside match_pairs)
    matcher = matchers.get(config)
    signature = matcher.signature()
    matches_path = work / f"matches-{matcher.name}-{config_hash(signature)}.h5"
    with _timed(result, "matches"):
        counts = match_pairs(matcher, scene.image_dir, pairs, matches_path)
    result.status["matches"] = "cached" if counts["matched"] == 0 and counts["failed"] == 0 else "computed"
    result.pairs_matched = len(pairs) - counts["failed"]
    if stop_after == "matches":
        return result

    # Merged keypoints: detector-based matchers already share keypoints across pairs.
    kp_path = work / "keypoints.h5"
    cell_px = None if getattr(matcher, "shares_keypoints", False) else float(config["merge"]["cell_px"])
    kp_key = config_hash(pairs_key, signature, cell_px)
    with _timed(result, "keypoints"):
        result.status["keypoints"] = stages.run_stage(
            kp_path, kp_key, lambda: merge_matches(matches_path, pairs, kp_path, cell_px)
        )
    if stop_after == "keypoints":
        return result

    # Verification
    ver_path = work / "verified.h5"
    ver_key = config_hash(kp_key, config["verification"], config["run"]["seed"])
    with _timed(result, "verification"):
        result.status["verification"] = stages.run_stage(
            ver_path, ver_key,
            lambda: verify_pairs(kp_path, pairs, ver_path, config["verification"], seed=int(config["run"]["seed"])),
        )
        verified = read_verified(ver_path)
    result.pairs_verified = len(verified)
    if stop_after == "verification":
        return result

    # Database
    db_path = work / "database.db"
    cam = config["cameras"]
    db_key = config_hash(ver_key, cam, {n: asdict(p) for n, p in priors.items()})

    def compute_database() -> dict:
        raw = read_all_merged_matches(kp_path, pairs)
        return write_database(db_path, priors, read_keypoints(kp_path), raw, verified, cam["model"], bool(cam["shared"]))

    with _timed(result, "database"):
        result.status["database"] = stages.run_stage(db_path, db_key, compute_database)
    if stop_after == "database":
        return result

    # Mapping
    sparse = work / "sparse"
    map_key = config_hash(db_key, config["mapping"])

    def compute_mapping() -> dict:
        if not verified:
            sparse.mkdir()
            return {"models": {}}
        models = run_mapping(db_path, scene.image_dir, sparse, config["mapping"])
        return {"models": {k: m.num_reg_images() for k, m in models.items()}}

    with _timed(result, "mapping"):
        result.status["mapping"] = stages.run_stage(sparse, map_key, compute_mapping)
        models = load_models(sparse)
    result.models = len(models)
    result.best_model = best_model(models)
    if result.best_model is not None:
        result.model_dir = str(sparse / str(result.best_model))
        result.poses = poses_by_name(models[result.best_model])
        result.registered = len(result.poses)
    else:
        result.problems.append("no model could be reconstructed")
    return result


def seed_everything(seed: int) -> None:
    """Seed Python, NumPy, OpenCV and torch (when loaded) so runs are repeatable."""
    import sys

    import cv2

    random.seed(seed)
    np.random.seed(seed)
    cv2.setRNGSeed(seed)
    if "torch" in sys.modules:
        sys.modules["torch"].manual_seed(seed)


@dataclass
class RunSummary:
    """Everything a run did: the layout found, the matcher used (and any fallback), per-scene results."""

    layout: str
    matcher: str
    matcher_fallback: str | None
    submission: str
    scenes: list[SceneResult]
    total_time: float = 0.0
    split: str | None = None

    def to_json(self) -> dict:
        """A JSON-serialisable form for ``summary.json``."""
        return {
            "layout": self.layout,
            "split": self.split,
            "matcher": self.matcher,
            "matcher_fallback": self.matcher_fallback,
            "submission": self.submission,
            "total_time": round(self.total_time, 3),
            "scenes": [s.to_json() for s in self.scenes],
        }

    def table(self) -> str:
        """The per-scene summary as a Markdown table."""
        head = "| scene | images | pairs | matched | verified | registered | " + " | ".join(STAGES) + " | notes |"
        sep = "|" + "---|" * (7 + len(STAGES))
        lines = [head, sep]
        for s in self.scenes:
            times = " | ".join(f"{s.times[k]:.1f}s" if k in s.times else "-" for k in STAGES)
            note = s.error or ("; ".join(s.problems[:2]) if s.problems else "")
            lines.append(
                f"| {s.key} | {s.images} | {s.pairs} | {s.pairs_matched} | {s.pairs_verified} | "
                f"{s.registered}/{s.images} | {times} | {note} |"
            )
        return "\n".join(lines)


def run(
    data: str | Path,
    out: str | Path,
    config: dict,
    work: str | Path = "work",
    scenes: list[str] | None = None,
    split: str | None = None,
    stop_after: str | None = None,
    plan: Callable[[SceneInput, dict, float], dict] | None = None,
) -> RunSummary:
    """Reconstruct every scene of ``data`` and write the submission ``out``; see the module docstring.

    ``plan(scene, config, elapsed_seconds)``, when given, returns the config to use for that scene
    (e.g. a time budget that lowers resolution or pair counts for late scenes).
    """
    t0 = time.perf_counter()
    work, out = Path(work), Path(out)
    layout: DataLayout = detect_layout(data, split=split, scenes=scenes)
    logger.info("found %s", layout.describe())
    work.mkdir(parents=True, exist_ok=True)
    save_config(config, work / "config.yaml")
    seed_everything(int(config["run"]["seed"]))
    try:
        import pycolmap

        pycolmap.logging.minloglevel = int(config["run"].get("colmap_log_level", 2))
    except AttributeError:  # pragma: no cover - older pycolmap
        pass
    matchers = MatcherProvider(config)
    poses: dict[tuple[str, str, str], Pose] = {}
    results = []
    write_submission(out, layout.rows, poses)
    for scene in layout.scenes:
        logger.info("scene %s: %d image(s)", scene.key, len(scene.names))
        scene_config = plan(scene, config, time.perf_counter() - t0) if plan else config
        try:
            res = reconstruct_scene(scene, work / scene.dataset / scene.scene, scene_config, matchers, stop_after)
        except Exception as exc:  # one broken scene must not cost the others their rows
            logger.error("scene %s failed: %s", scene.key, exc)
            logger.debug("%s", traceback.format_exc())
            res = SceneResult(scene.key, images=len(scene.names), problems=list(scene.problems), error=f"{type(exc).__name__}: {exc}")
        results.append(res)
        for name, pose in res.poses.items():
            poses[(scene.dataset, scene.scene, name)] = pose
        write_submission(out, layout.rows, poses)
        logger.info("scene %s: %d/%d registered (%s)%s", scene.key, res.registered, res.images,
                    ", ".join(f"{k} {v:.1f}s" for k, v in res.times.items()),
                    f"; model {res.model_dir}" if res.model_dir else "")
    summary = RunSummary(layout.describe(), matchers.name, matchers.fallback, str(out), results,
                         time.perf_counter() - t0, layout.split)
    write_text_atomic(work / "summary.json", json.dumps(summary.to_json(), indent=1, sort_keys=True))
    return summary


def build_parser() -> argparse.ArgumentParser:
    """The ``reconstruct`` command's options."""
    p = argparse.ArgumentParser(
        prog="python -m pipeline reconstruct",
        description="Reconstruct IMC2023/IMC2024 scenes or a folder of images and write an IMC submission.",
    )
    p.add_argument("--data", type=Path, default=None,
                   help="competition root (train/, test/) or a folder of images; default: the embedded synthetic "
                        "scene, rendered on first use into WORK/synthetic-data")
    p.add_argument("--out", required=True, type=Path, help="submission CSV to write")
    p.add_argument("--config", default=None, help="YAML config (default configs/default.yaml)")
    p.add_argument("--matcher", choices=["topicfm", "sift"], help="matcher (overrides matcher.name)")
    p.add_argument("--work", type=Path, default=Path("work"), help="work folder for cached stage outputs (default ./work)")
    p.add_argument("--scenes", nargs="+", metavar="DATASET/SCENE", help="only these scenes")
    p.add_argument("--split", choices=["train", "test"], help="which split to use (default: test when a sample submission exists)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override any config key, e.g. --set verification.threshold_px=0.75 (repeatable)")
    p.add_argument("--stop-after", choices=STAGES, help="stop every scene after this stage (rerun to resume)")
    return p


def default_data(work: Path) -> Path:
    """The embedded default input: a 12-image synthetic scene with exact ground truth, rendered once."""
    from pipeline.synth import make_scene

    root = work / "synthetic-data"
    if not (root / "train" / "train_labels.csv").exists():
        logger.info("no --data given: rendering the embedded synthetic scene into %s", root)
        make_scene(root, n_images=12, seed=0)
    return root


def score_against_labels(data: Path, split: str | None, submission: Path) -> dict[str, dict] | None:
    """IMC2023 and IMC2024 scores of a train-split submission when its labels are present, else None."""
    from pipeline.evaluate import evaluate

    folder = data / "train"
    labels, thresholds = folder / "train_labels.csv", folder / "train_thresholds.csv"
    if split == "test" or not labels.is_file() or not thresholds.is_file():
        return None
    return {m: evaluate(labels, thresholds, submission, metric=m, allow_missing=True) for m in ("imc2023", "imc2024")}


def cli(argv: list[str]) -> int:
    """``python -m pipeline reconstruct``: run, print the per-scene summary (and scores on labelled data)."""
    args = build_parser().parse_args(argv)
    overrides = list(args.overrides)
    if args.matcher:
        overrides.append(f"matcher.name={args.matcher}")
    try:
        config = load_config(args.config, overrides)
        data = args.data if args.data is not None else default_data(args.work)
        summary = run(data, args.out, config, args.work, args.scenes, args.split, args.stop_after)
    except (ConfigError, LayoutError) as exc:
        logger.error("%s", exc)
        return 2
    print(summary.table())
    if summary.matcher_fallback:
        print(f"\nNOTE: {summary.matcher_fallback}")
    if args.stop_after is None:
        try:
            scores = score_against_labels(data, summary.split, args.out)
        except ValueError as exc:  # labels that do not fit the data: report, but the run itself succeeded
            logger.warning("could not score against the train labels: %s", exc)
            scores = None
        if scores:
            ran = {s.key for s in summary.scenes}
            print("\n| scene | mAA imc2023 | mAA imc2024 |\n|---|---:|---:|")
            for key in sorted(ran & set(scores["imc2023"]["scenes"])):
                print(f"| {key} | {scores['imc2023']['scenes'][key]:.4f} | {scores['imc2024']['scenes'][key]:.4f} |")
    print(f"\nsubmission: {summary.submission} ({summary.total_time:.1f}s)")
    return 0
