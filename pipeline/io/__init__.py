"""The files that pass data between stages, each format documented once in its own module.

* :mod:`pipeline.io.pairs_file`: ``pairs.txt``, one ``name0 name1`` per line (names percent-encoded);
* :mod:`pipeline.io.matches_h5`: ``matches-*.h5``, raw per-pair matches of stage 2;
* :mod:`pipeline.io.keypoints_h5`: ``keypoints.h5``, merged keypoints and index matches of stage 3;
* :mod:`pipeline.io.verified_h5`: ``verified.h5``, fundamental matrices and inliers of stage 4.
"""

from pipeline.io.pairs_file import Pair, exhaustive_pairs, normalise_pairs, read_pairs, write_pairs

__all__ = ["Pair", "exhaustive_pairs", "normalise_pairs", "read_pairs", "write_pairs"]
