#!/usr/bin/env bash
# Build the offline wheelhouse the Kaggle notebook installs from (Kaggle notebooks have no internet).
#
# Run on a machine WITH internet access, from anywhere:
#     notebooks/build_wheelhouse.sh [OUT_DIR]          # default OUT_DIR: <repo>/wheelhouse (git-ignored)
# then upload OUT_DIR as a Kaggle dataset named "topicfm-sfm-wheelhouse" (files only, no subfolders):
#     kaggle datasets init -p OUT_DIR   # edit the title/slug in OUT_DIR/dataset-metadata.json
#     kaggle datasets create -p OUT_DIR
# and attach it to the notebook (it appears as /kaggle/input/topicfm-sfm-wheelhouse).
#
# OUT_DIR receives:
#   * topicfm_sfm_pipeline-<version>-py3-none-any.whl   the project (pip wheel . --no-deps)
#   * wheels of the runtime dependencies of pyproject.toml for Kaggle's interpreter and platform
#     (pip download --only-binary=:all:), torch excluded by default: Kaggle images ship a CUDA torch; OpenCV
#     is no dependency (Kaggle's opencv-python stays the one cv2); the "ray" extra only with WITH_RAY=1
#   * configs/*.yaml copied flat next to the wheels (the wheel does not contain configs/); the
#     notebook's CONFIG defaults to <wheelhouse>/kaggle.yaml
#
# Environment:
#   PYTHON_VERSION  interpreter of the Kaggle image (default 3.11)
#   PLATFORMS       wheel platform tags accepted (default "manylinux2014_x86_64 manylinux_2_28_x86_64")
#   WITH_TORCH=1    also download torch (large; only if the Kaggle image's torch is unsuitable)
#   WITH_RAY=1      also download ray (the "ray" extra: matching on Ray, one actor per GPU on a 2-GPU session)
#   WITH_OPENCV=1   also download opencv-python-headless (the "opencv" extra: for an image without OpenCV)
#   DRY_RUN=1       build the project wheel and the configs, print the download command instead of running it
set -euo pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
OUT="$(mkdir -p "${1:-$REPO/wheelhouse}" && cd "${1:-$REPO/wheelhouse}" && pwd)"
PYTHON_VERSION="${PYTHON_VERSION:-3.11}"
PLATFORMS="${PLATFORMS:-manylinux2014_x86_64 manylinux_2_28_x86_64}"
WITH_TORCH="${WITH_TORCH:-0}"
WITH_RAY="${WITH_RAY:-0}"
WITH_OPENCV="${WITH_OPENCV:-0}"
DRY_RUN="${DRY_RUN:-0}"
PYTHON="${PYTHON:-python3}"

echo "wheelhouse: $OUT"
"$PYTHON" -m pip wheel "$REPO" --no-deps -w "$OUT"
cp "$REPO"/configs/*.yaml "$OUT/"

requirements="$OUT/requirements-kaggle.txt"
"$PYTHON" - "$REPO/pyproject.toml" "$WITH_TORCH" "$WITH_RAY" "$WITH_OPENCV" > "$requirements" <<'PY'
import re
import sys
import tomllib

with open(sys.argv[1], "rb") as fh:
    project = tomllib.load(fh)["project"]
dependencies = list(project["dependencies"])
for extra, flag in (("ray", sys.argv[3]), ("opencv", sys.argv[4])):
    if flag == "1":
        dependencies += project["optional-dependencies"][extra]
for dep in dependencies:
    name = re.split(r"[<>=!~;\[ ]", dep, maxsplit=1)[0].lower()
    if name == "torch" and sys.argv[2] != "1":
        continue
    print(dep)
PY
echo "dependencies ($requirements):"
sed 's/^/  /' "$requirements"

platform_args=()
for platform in $PLATFORMS; do
    platform_args+=(--platform "$platform")
done
download=("$PYTHON" -m pip download -r "$requirements" -d "$OUT" --only-binary=:all:
          --python-version "$PYTHON_VERSION" --implementation cp "${platform_args[@]}")
if [ "$DRY_RUN" = "1" ]; then
    echo "DRY_RUN: would run: ${download[*]}"
else
    "${download[@]}"
fi
echo "done: $(ls "$OUT" | wc -l) files in $OUT"
