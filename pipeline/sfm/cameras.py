"""Camera priors (each image's size and prior focal length, EXIF when present) and camera grouping
(which images share one camera, so their intrinsics are refined jointly)."""

from __future__ import annotations

from dataclasses import dataclass

from pipeline.io.survey import ImageInfo

__all__ = ["CameraPrior", "camera_groups", "camera_priors"]


@dataclass(frozen=True)
class CameraPrior:
    """Size and prior focal length (pixels) of one image; ``from_exif`` says where the focal came from."""

    width: int
    height: int
    focal: float
    from_exif: bool
    known: tuple[str, tuple[float, ...]] | None = None  # a known camera (cameras.file): COLMAP model name, parameters


MAX_CAPTURE_SIZES = 2  # images without EXIF share cameras by size when they come in at most this many sizes


def camera_groups(infos: dict[str, ImageInfo], mode: str) -> tuple[dict[str, int], str]:
    """Camera index of each image (numbered in name order) and a one-line reason for the grouping.

    * ``per_image``: one camera per image (every focal length refined alone);
    * ``per_size``: one camera per image size;
    * ``auto``: images whose EXIF names a camera (make, model, focal) share a camera with the images of
      the same EXIF and size; images without EXIF share by size when they look like one capture (at
      most ``MAX_CAPTURE_SIZES`` sizes among them, e.g. landscape and portrait), else keep per-image
      cameras (a mixed collection).
    """
    names = sorted(infos)
    no_exif_sizes = {(infos[n].width, infos[n].height) for n in names if not _has_camera_exif(infos[n])}
    one_capture = len(no_exif_sizes) <= MAX_CAPTURE_SIZES

    def key(name: str) -> tuple:
        i = infos[name]
        if mode == "per_image":
            return ("image", name)
        if mode == "per_size":
            return ("size", i.width, i.height)
        if _has_camera_exif(i):
            return ("exif", i.make, i.model, round(float(i.exif_focal or 0.0), 1), i.width, i.height)
        return ("size", i.width, i.height) if one_capture else ("image", name)

    ids: dict[tuple, int] = {}
    groups = {n: ids.setdefault(key(n), len(ids)) for n in names}
    kinds = {k[0] for k in ids}
    if mode != "auto":
        reason = f"cameras.mode={mode}: {len(ids)} camera(s) for {len(names)} image(s)"
    elif kinds == {"image"} or len(ids) == len(names) > 1:
        reason = (f"auto: {len(ids)} per-image cameras (a mixed collection: {len(no_exif_sizes)} image sizes "
                  "without camera EXIF)")
    else:
        by = [f"{sum(1 for k in ids if k[0] == kind)} by {label}" for kind, label in
              (("exif", "EXIF make/model/focal/size"), ("size", "image size"), ("image", "image (mixed sizes)")) if kind in kinds]
        reason = f"auto: {len(ids)} camera(s) for {len(names)} image(s) ({', '.join(by)})"
    return groups, reason


def _has_camera_exif(info: ImageInfo) -> bool:
    return bool(info.make or info.model) and info.exif_focal is not None


def camera_priors(infos: dict[str, ImageInfo], focal_prior: float) -> dict[str, CameraPrior]:
    """Each image's prior: EXIF focal when present, else ``focal_prior * max(width, height)``."""
    return {
        name: CameraPrior(i.width, i.height, i.exif_focal or float(focal_prior) * max(i.width, i.height), i.exif_focal is not None)
        for name, i in infos.items()
    }
