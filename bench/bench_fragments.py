"""Scenes that break into pieces: rendered turntable rings of a low-texture object on a dark background
(``pipeline.synth.turntable``), reconstructed with the round-2 defaults (no model merging, no final bundle
adjustment, no relaxed pass), with today's defaults but no relaxed pass, and with today's defaults (merging,
final bundle adjustment and the relaxed pass on), in one invocation.

For every scene and config: the models the mapper returned (their sizes), the models left after
merging and the relaxed pass, the share of the views in the largest model, and the IMC2023 / IMC2024
mAA. The question it answers: does the default put at least 90% of the views of a fragmenting scene
in one model, and what does it do to the scenes that did not fragment?

    python bench/bench_fragments.py --json fragments.json          # 3 seeds x rings of 36 and 16 views
    python bench/bench_fragments.py --views 48 16 12 --seeds 0 1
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
from pipeline.infra import hardware  # noqa: E402
from pipeline.metrics.evaluate import evaluate  # noqa: E402
from pipeline.run.runner import run  # noqa: E402
from pipeline.stages.cache import done_info  # noqa: E402
from pipeline.synth import make_scene  # noqa: E402

logger = logging.getLogger("bench_fragments")

CONFIGS = {
    "round-2 defaults": ["mapping.merge_models=false", "mapping.relaxed_pass=false", "mapping.final_ba=false"],
    "defaults without the relaxed pass": ["mapping.relaxed_pass=false"],
    "defaults": [],
}


def main(argv: list[str] | None = None) -> int:
    """Render the rings, run both configs, print the table."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--views", type=int, nargs="+", default=[36, 16], help="ring sizes")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--size", default="640x480")
    p.add_argument("--work", type=Path, default=None)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    width, height = (int(v) for v in args.size.split("x"))
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_fragments_"))
    root = work / "data"
    scenes = []
    for n in args.views:
        for seed in args.seeds:
            name = f"ring{n}-seed{seed}"
            make_scene(root, n_images=n, seed=seed, size=(width, height), dataset="turntable", scene=name,
                       layout="turntable")
            scenes.append(name)
    labels, thresholds = root / "train" / "train_labels.csv", root / "train" / "train_thresholds.csv"
    print(f"hardware: {hardware.describe()}\n")
    rows, table = [], {}
    for config_name, overrides in CONFIGS.items():
        config = load_config(None, ["matcher.name=sift", *overrides])
        out = work / f"{config_name.replace(' ', '-')}.csv"
        t0 = time.perf_counter()
        summary = run(root, out, config, work / "stages", split="train")
        seconds = time.perf_counter() - t0
        scores = {m: evaluate(labels, thresholds, out, metric=m, allow_missing=True)["scenes"] for m in ("imc2023", "imc2024")}
        for res in summary.scenes:
            info = done_info(work / "stages" / res.key / "sparse")
            mapper = info.get("mapper_models") or sorted(info.get("models", {}).values(), reverse=True)
            final = sorted(info.get("models", {}).values(), reverse=True)
            best = final[0] if final else 0
            entry = {"scene": res.key, "config": config_name, "views": res.images, "mapper_models": mapper,
                     "models": final, "in_largest": best / max(1, res.images),
                     "imc2023": scores["imc2023"].get(res.key, 0.0), "imc2024": scores["imc2024"].get(res.key, 0.0)}
            table[(res.key, config_name)] = entry
            rows.append(entry)
        logger.warning("%s: %.0f s", config_name, seconds)
    lines = ["| scene | config | models from the mapper | models after | views in the largest | mAA IMC2023 | mAA IMC2024 |",
             "|---|---|---|---|---:|---:|---:|"]
    for name in scenes:
        for config_name in CONFIGS:
            e = table[(f"turntable/{name}", config_name)]
            lines.append(f"| {name} | {config_name} | {len(e['mapper_models'])} ({', '.join(map(str, e['mapper_models']))}) | "
                         f"{len(e['models'])} ({', '.join(map(str, e['models']))}) | {100 * e['in_largest']:.0f}% | "
                         f"{e['imc2023']:.3f} | {e['imc2024']:.3f} |")
    means = ["", "| config | mean mAA IMC2023 | mean mAA IMC2024 | scenes with >= 90% of the views in one model |",
             "|---|---:|---:|---:|"]
    for config_name in CONFIGS:
        es = [table[(f"turntable/{n}", config_name)] for n in scenes]
        means.append(f"| {config_name} | {sum(e['imc2023'] for e in es) / len(es):.3f} | "
                     f"{sum(e['imc2024'] for e in es) / len(es):.3f} | {sum(e['in_largest'] >= 0.9 for e in es)}/{len(es)} |")
    text = "\n".join(lines + means)
    print(text)
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "markdown": text}, indent=1))
    if args.work is None:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
