"""The pairs stage: which image pairs of the scene to match (the strategies of ``pairs.strategies``,
:mod:`pipeline.pairing`), written as ``pairs.txt`` (:mod:`pipeline.io.pairs_file`). Its key holds the
``pairs`` section, and TopicFM's settings and the list's content only when ``topics`` or ``file`` is used."""

from __future__ import annotations

from pathlib import Path

from pipeline.io.pairs_file import write_pairs
from pipeline.io.survey import read_survey
from pipeline.pairing import pairs_signature, select_pairs
from pipeline.stages import StageInputs
from pipeline.stages.cache import note


def key_parts(conf: dict, inputs: StageInputs) -> object:
    """What the pairs depend on besides the images (see :func:`pipeline.pairing.pairs_signature`)."""
    scene = inputs.scene()
    return pairs_signature(conf["pairs"], conf["matcher"]["topicfm"], (scene.dataset, scene.scene))


def run(conf: dict, inputs: StageInputs, out: Path) -> Path:
    """Select the pairs of the scene's usable images and write them to ``out``."""
    scene = inputs.scene()
    names = sorted(read_survey(inputs["images"]))
    pairs, counts = select_pairs(scene.image_dir, names, conf["pairs"], conf["matcher"]["topicfm"],
                                 (scene.dataset, scene.scene))
    write_pairs(out, pairs)
    note(out, pairs=len(pairs), counts=counts)
    return out
