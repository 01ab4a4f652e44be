"""Every config key does something and is in the cache key of what it changes.

Each key of ``configs/default.yaml`` is classified below: keyed by a stage (its whole section goes into the
stage's sidecar key: the sections of its row of ``pipeline.stages.TABLE``), keyed by the matcher's signature (the
matches file's key), read fresh on every run (nothing cached depends on it), or operational (how the
work is run, never what it produces). A new key must be classified here, and a key of the matcher must
change the signature unless it is listed as not changing the matches.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from pipeline.config import defaults, leaf_keys, load_config
from pipeline.io.digest import stage_key
from pipeline.matchers import load_matcher
from pipeline.pairing import pairs_signature
from pipeline.stages import TABLE, stage_config

REPO = Path(__file__).resolve().parents[1]

# Sections whose every key goes into a stage key because the stage hashes the whole section.
STAGE_SECTIONS = {
    "pairs": "pairs.txt (pairs_signature: the whole section)",
    "orientation": "orientation.json",
    "keypoints": "keypoints.h5 (cell_px)",
    "verification": "verified.h5",
    "cameras": "database.db",
    "mapping": "sparse/",
    "masks": "keypoints.h5 (the masks' content: pipeline.stages.keypoints.key_parts)",
}
# Keys that are not in any cache key, and why that is right.
NOT_CACHED = {
    "run.seed": "keyed: verification and mapping put it in their keys (checked below)",
    "run.colmap_log_level": "operational: how much COLMAP logs",
    "run.colmap_timeout_s": "operational: when a hung COLMAP child is stopped (a stopped stage is not marked done)",
    "run.executor": "operational: in-process or on Ray; the same matches either way (tests/test_ray.py)",
    "run.ray.": "operational: where and how many Ray workers run; the same matches (tests/test_ray.py)",
    "imc2025.": "read fresh: the clustering of an IMC2025 dataset is computed on every run from its models",
    "fmatrix.": "read fresh: the IMC2022 fmatrix command caches nothing",
    "gps.": "read fresh: --model-out aligns the models it writes; the work folder's models stay as mapped",
    "matcher.second_size": "keyed: the refined matcher's signature holds it (checked below)",
    "matcher.crops": "keyed: the refined matcher's signature holds it (checked below)",
    "matcher.name": "keyed: the matcher's signature holds its name, and the matches file is named after it",
    "matcher.topicfm.": "keyed by TopicFM's signature (checked below)",
    "matcher.sift.": "keyed by SIFT's signature (checked below)",
    "matcher.hloc.": "keyed: the hloc matcher's signature holds both files' sha1 (tests/test_hloc_interchange.py)",
}
# Matcher keys that do not change the matches, so their signature leaves them out (or holds what they resolve to).
SAME_MATCHES = {
    "sift": {"precision": "chooses the candidate search, which finds the same matches (tests/test_hardware.py)",
             "device": "the same search on another device"},
    "topicfm": {"device": "the resolved device type is in the signature",
                "precision": "the resolved precision (fp32 / bf16 / fp16) is in the signature",
                "chunk_size": "the memory-bounded coarse matching gives the same matches (tests/test_topicfm.py)",
                "allow_pickle": "whether a pickling checkpoint may be loaded, not what it holds",
                "weights": "the weights' content (sha1), not their path, is in the signature",
                "random_init": "recorded as the weights entry random_init(seed=0)"},
}
# Another valid value for each matcher key whose change must change the signature.
CHANGED = {
    "sift": {"max_size": 800, "max_keypoints": 1000, "root_sift": False, "upright": True, "ratio": 0.9,
             "mutual": False, "clahe": 2.0, "contrast_threshold": 0.01, "backend": "colmap", "affine_shape": True,
             "domain_size_pooling": True, "guided": True, "guided_px": 3.0},
    "topicfm": {"variant": "plus", "max_size": 640, "match_threshold": 0.3},
}


def _classified(key: str) -> bool:
    return key.split(".")[0] in STAGE_SECTIONS or any(key == k or (k.endswith(".") and key.startswith(k)) for k in NOT_CACHED)


def test_every_key_is_classified_and_every_class_names_real_keys() -> None:
    keys = leaf_keys(load_config(None, []))
    assert [k for k in keys if not _classified(k)] == []
    for entry in NOT_CACHED:  # no stale entry: each names at least one key of today's config
        assert any(k == entry or (entry.endswith(".") and k.startswith(entry)) for k in keys), entry
    assert set(STAGE_SECTIONS) <= {k.split(".")[0] for k in keys}


def test_every_key_is_read_by_the_code() -> None:
    """A key nothing reads is a promise the config cannot keep: its last name must be read somewhere
    in pipeline/ outside the config schema."""
    code = "\n".join(p.read_text() for p in (REPO / "pipeline").rglob("*.py") if p.name != "config.py")
    unread = [k for k in leaf_keys(load_config(None, []))
              if not re.search(rf"""["']{re.escape(k.split(".")[-1])}["']""", code)]
    assert unread == []


def test_the_stage_sections_are_what_the_stages_hash() -> None:
    sections = {stage.name: set(stage.sections) for stage in TABLE}  # the stage table: what each stage is given
    assert {"verification", "run.seed"} <= sections["verification"] and "cameras" in sections["database"]
    assert {"mapping", "run.seed"} <= sections["mapping"] and {"cameras", "mapping", "run.seed"} <= sections["camera_check"]
    assert "orientation" in sections["orientation"] and "keypoints" in sections["keypoints"]
    for stage in TABLE:  # a stage without its own key_parts hashes exactly the config it is given
        if stage.sections and not hasattr(stage.load(), "key_parts"):
            conf = load_config(None, [])
            first = stage.sections[0]
            key = next(k for k in leaf_keys(defaults(first)) if isinstance(_value(conf, f"{first}.{k}"), (int, float)))
            changed = load_config(None, [f"{first}.{key}={_other(_value(conf, f'{first}.{key}'))}"])
            assert stage_key(stage_config(conf, stage.sections)) != stage_key(stage_config(changed, stage.sections)), stage
    conf = load_config(None, [])
    base = stage_key(pairs_signature(conf["pairs"], conf["matcher"]["topicfm"]))
    for key in leaf_keys(conf["pairs"]):
        if key in ("strategies", "file"):
            continue  # choosing the file strategy needs a list on disk (tests/test_hloc_interchange.py)
        changed = load_config(None, [f"pairs.{key}={_other(defaults('pairs.' + key))}"])
        assert stage_key(pairs_signature(changed["pairs"], changed["matcher"]["topicfm"])) != base, key


def _value(config: dict, dotted: str) -> object:
    node = config
    for part in dotted.split("."):
        node = node[part]
    return node


def _other(value: object) -> object:
    """Another valid value of the same kind (for sections whose keys are only hashed)."""
    if isinstance(value, bool):
        return str(not value).lower()
    if isinstance(value, int):
        return value + 1
    if isinstance(value, float):
        return round(value * 0.9, 6) if value else 0.1
    raise TypeError(value)


@pytest.mark.parametrize("name", ["sift", "topicfm"])
def test_every_matcher_key_that_changes_matches_changes_the_signature(name: str) -> None:
    base = {**defaults(f"matcher.{name}"), "device": "cpu"}
    if name == "topicfm":
        base.update(weights=None, random_init=True, max_size=320)
    assert set(base) == set(CHANGED[name]) | set(SAME_MATCHES[name])  # a new key must be put in one of them
    signature = load_matcher(name, **base).signature()
    for key, value in CHANGED[name].items():
        assert value != base[key], key
        changed = {**base, key: value}
        if key in ("affine_shape", "domain_size_pooling"):
            changed["backend"] = "colmap"  # COLMAP's SIFT alone has them
            signature = load_matcher(name, **{**base, "backend": "colmap"}).signature()
        assert load_matcher(name, **changed).signature() != signature, key
        signature = load_matcher(name, **base).signature()


@pytest.mark.parametrize("override", ["matcher.second_size=2400", "matcher.crops=true"])
def test_the_refining_keys_change_the_matchers_signature(override: str) -> None:
    from pipeline.matchers.provider import MatcherProvider

    plain = load_config(None, ["matcher.name=sift", "matcher.sift.device=cpu"])
    changed = load_config(None, ["matcher.name=sift", "matcher.sift.device=cpu", override])
    assert MatcherProvider(plain).get().signature() != MatcherProvider(changed).get().signature()
