"""``python -m pipeline synth``: the command line of the synthetic scene generator."""

from __future__ import annotations

import argparse
from pathlib import Path

from pipeline.infra.invocation import program
from pipeline.infra.paths import check_claim, claim
from pipeline.synth.files import make_scene
from pipeline.synth.imc2025 import make_imc2025
from pipeline.synth.render import TEXTURE_STYLES

KIND = "synth"  # the marker's kind in the folders this command writes (pipeline.infra.paths.claim)


def _parse_size(text: str) -> tuple[int, int]:
    """Parse 'WxH' into (W, H)."""
    try:
        width, height = (int(x) for x in text.lower().split("x"))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected WxH such as 640x480, got {text!r}") from exc
    return width, height


def _parse_offset(text: str) -> tuple[float, float]:
    """Parse --principal-offset 'DX,DY' (shares of the width and height)."""
    try:
        dx, dy = (float(x) for x in text.split(","))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected DX,DY such as 0.03,-0.02, got {text!r}") from exc
    return dx, dy


def _parse_rotations(text: str) -> float | list[int] | dict[int, int]:
    """Parse --rotate-views: a fraction ('0.25'), view indices ('1,4') or index:degrees ('1:90,4:180')."""
    try:
        if ":" in text:
            return {int(i): int(d) for i, d in (item.split(":") for item in text.split(","))}
        if "." in text:
            return float(text)
        return [int(i) for i in text.split(",")]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(
            f"expected a fraction (0.25), view indices (1,4) or index:degrees (1:90,4:180), got {text!r}") from exc


def cli(argv: list[str]) -> int:
    """``python -m pipeline synth``: render the synthetic scene (see the ``pipeline.synth`` docstring)."""
    parser = argparse.ArgumentParser(
        prog=f"{program()} synth",
        description="Render a synthetic piecewise-planar scene with exact ground truth in Kaggle IMC2023 layout "
                    "(or, with --imc2025, a flat IMC2025 dataset mixing several scenes and distractors).",
    )
    parser.add_argument("--out", required=True, type=Path, help="output folder (gets train/...)")
    parser.add_argument("--images", type=int, default=None,
                        help="number of views (per scene with --imc2025; default 12, 8 with --imc2025; "
                             ">=36 spans a full ring)")
    parser.add_argument("--seed", type=int, default=0, help="random seed; same seed -> byte-identical files")
    parser.add_argument("--size", type=_parse_size, default=None,
                        help="image size WxH (default 640x480, 320x240 with --imc2025)")
    parser.add_argument("--dataset", default="synthetic", help="dataset name (default synthetic)")
    parser.add_argument("--scene", default="box-scene", help="scene name (default box-scene; not with --imc2025)")
    hard = parser.add_argument_group("harder scenes")
    hard.add_argument("--texture", choices=sorted(TEXTURE_STYLES), default="normal",
                      help="surface texture (low: nearly textureless)")
    hard.add_argument("--layout", choices=["arc", "turntable", "street"], default="arc",
                      help="turntable: a low-texture object on a dark background seen from a ring, the lamp turning "
                           "with the camera (with --texture, --rotate-views and --focal-scale; not with --imc2025); "
                           "street: a camera walking past a long row of buildings, each view overlapping only its "
                           "neighbours (scale tests; no other option)")
    hard.add_argument("--look", choices=["turntable", "hard"], default=None,
                      help="with --layout turntable: hard renders it as real captures of small plaster objects look "
                           "(darker, a sheen on every face, cast shadows, a soft lens, JPEG)")
    hard.add_argument("--rotate-views", type=_parse_rotations, default=None, metavar="SPEC",
                      help="roll views by 90/180/270 degrees: a fraction (0.25), indices (1,4) or index:deg (1:90)")
    hard.add_argument("--cameras", type=int, default=1, help="intrinsics groups (view i in group i %% N, focal 1x..0.7x)")
    hard.add_argument("--wide-baseline", type=float, nargs="?", const=True, default=False, metavar="DEG",
                      help="arc step 25 degrees (or DEG) instead of 10")
    hard.add_argument("--gap", type=float, default=0.0, metavar="DEG",
                      help="DEG more degrees between the two halves of the arc: a weak link (not with --imc2025)")
    hard.add_argument("--principal-offset", type=_parse_offset, default=(0.0, 0.0), metavar="DX,DY",
                      help="principal point off the centre by DX x width, DY x height (not with --imc2025)")
    hard.add_argument("--focal-scale", type=float, default=1.0, metavar="S",
                      help="focal length times S (above 1: narrower field of view; not with --imc2025)")
    imc = parser.add_argument_group("IMC2025 dataset")
    imc.add_argument("--imc2025", action="store_true", help="write a flat IMC2025 dataset (train/<dataset>/*.png)")
    imc.add_argument("--scenes", type=int, default=3, help="scenes mixed in the dataset (default 3)")
    imc.add_argument("--distractors", type=int, default=5, help="single-view outlier images (default 5)")
    imc.add_argument("--sample-submission", action="store_true", help="also write DIR/sample_submission.csv")
    args = parser.parse_args(argv)
    options = {"texture": args.texture, "rotate_views": args.rotate_views, "cameras": args.cameras,
               "wide_baseline": args.wide_baseline}
    if args.imc2025 and (args.gap or args.principal_offset != (0.0, 0.0) or args.focal_scale != 1.0
                         or args.layout != "arc" or args.look):
        parser.error("--gap, --principal-offset, --focal-scale, --layout and --look are for one scene, not with --imc2025")
    if args.look and args.layout != "turntable":
        parser.error("--look is for --layout turntable")
    if not 0.0 <= args.gap < 360.0:  # also rejects nan
        parser.error(f"--gap must be in [0, 360) degrees, got {args.gap}")
    check_claim(args.out, KIND, "--out")  # never over files this command did not write (one line, exit 2)
    claim(args.out, KIND)
    if args.imc2025:
        make_imc2025(args.out, n_scenes=args.scenes, n_distractors=args.distractors,
                     images_per_scene=8 if args.images is None else args.images, seed=args.seed,
                     size=(320, 240) if args.size is None else args.size, dataset=args.dataset,
                     sample_submission=args.sample_submission, **options)
    else:
        make_scene(args.out, n_images=12 if args.images is None else args.images, seed=args.seed,
                   size=(640, 480) if args.size is None else args.size, dataset=args.dataset, scene=args.scene,
                   gap_deg=args.gap, principal_offset=args.principal_offset, focal_scale=args.focal_scale,
                   layout=args.layout, look=args.look, **options)
    return 0
