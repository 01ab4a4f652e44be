"""The README main command with each ``matcher.sift.precision`` (fp32, bf16, auto), timed in one
invocation on this machine, with the submissions compared byte for byte.

Each run is the real command (``python -m pipeline reconstruct --out ... --work ...`` on the embedded
synthetic scene, rendered anew in its own fresh work folder), so the times include start-up and
rendering. Prints the hardware line, each run's wall time and matching-stage time, the ratio of
``auto`` to the faster of ``fp32`` and ``bf16``, and whether the three submissions are identical.

    python bench/bench_precision.py                 # one run each (~2-4 min on 2 cores)
    python bench/bench_precision.py --repeats 2     # interleaved repeats, medians
"""

from __future__ import annotations

import argparse
import hashlib
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipeline.infra import hardware  # noqa: E402

PRECISIONS = ("fp32", "bf16", "auto")


def run_once(precision: str, root: Path) -> tuple[float, float, str]:
    """Wall time, matching-stage time and sha256 of the submission of one main command."""
    work, out = root / f"work-{precision}", root / f"{precision}.csv"
    cmd = [sys.executable, "-m", "pipeline", "reconstruct", "--out", str(out), "--work", str(work),
           "--set", f"matcher.sift.precision={precision}"]
    t = time.perf_counter()
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        raise SystemExit(f"{precision}: exit {proc.returncode}\n{proc.stderr[-2000:]}")
    summary = json.loads((work / "summary.json").read_text())
    matching = sum(s["times"].get("matches", 0.0) for s in summary["scenes"])
    return wall, matching, hashlib.sha256(out.read_bytes()).hexdigest()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=1)
    args = parser.parse_args()
    print(f"hardware: {hardware.describe()}")
    for p in ("fp32", "bf16", "auto"):
        print(f"  matcher.sift.precision={p}: {' '.join(hardware.sift_search(p, 'cpu'))}")
    walls: dict[str, list[float]] = {p: [] for p in PRECISIONS}
    matching: dict[str, list[float]] = {p: [] for p in PRECISIONS}
    digests: dict[str, set[str]] = {p: set() for p in PRECISIONS}
    for _ in range(args.repeats):
        for p in PRECISIONS:
            with tempfile.TemporaryDirectory() as tmp:
                wall, match, digest = run_once(p, Path(tmp))
            walls[p].append(wall)
            matching[p].append(match)
            digests[p].add(digest)
            print(f"  {p}: {wall:.1f} s wall, matching {match:.1f} s", file=sys.stderr, flush=True)
    med = {p: statistics.median(walls[p]) for p in PRECISIONS}
    print("\n| matcher.sift.precision | wall s (median) | matching s (median) | submission sha256 |")
    print("|---|---:|---:|---|")
    for p in PRECISIONS:
        print(f"| {p} | {med[p]:.1f} | {statistics.median(matching[p]):.1f} | {', '.join(sorted(digests[p]))[:16]} |")
    fastest = min(med["fp32"], med["bf16"])
    identical = len(set().union(*digests.values())) == 1
    print(f"\nauto / faster of fp32 and bf16: {med['auto'] / fastest:.2f}x; submissions identical: "
          f"{'yes' if identical else 'NO'}")


if __name__ == "__main__":
    main()
