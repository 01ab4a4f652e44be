"""Every file format of the project, documented once in its own module, and how files are written and read:

* images (:mod:`~pipeline.io.images`: reading with clear errors, EXIF), ``scene.json``
  (:mod:`~pipeline.io.scene_file`), ``images.json`` (:mod:`~pipeline.io.survey`), ``pairs.txt``
  (:mod:`~pipeline.io.pairs_file`), ``orientation.json`` (:mod:`~pipeline.io.orientation_file`), ``matches.h5``
  (:mod:`~pipeline.io.matches_h5`), ``keypoints.h5`` (:mod:`~pipeline.io.keypoints_h5`), ``verified.h5``
  (:mod:`~pipeline.io.verified_h5`), COLMAP models (:mod:`~pipeline.io.models`), hloc's files
  (:mod:`~pipeline.io.hloc_h5`);
* atomic writes (:mod:`~pipeline.io.atomic`), bounded reads of untrusted files (:mod:`~pipeline.io.limits`),
  content identities for cache keys (:mod:`~pipeline.io.digest`), HDF5 files opened with errors that name them
  (:mod:`~pipeline.io.h5`).
"""

from pipeline.io.pairs_file import Pair, exhaustive_pairs, normalise_pairs, read_pairs, write_pairs

__all__ = ["Pair", "exhaustive_pairs", "normalise_pairs", "read_pairs", "write_pairs"]
