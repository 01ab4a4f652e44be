"""One source of truth for configuration: every key is in configs/default.yaml, in the schema, settable
with --set, and every key the code reads during a run exists."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import yaml

from pipeline.config import DEFAULT_CONFIG, SCHEMA, ConfigError, defaults, leaf_keys, load_config

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def test_schema_and_default_yaml_name_the_same_keys() -> None:
    assert set(leaf_keys(defaults())) == set(SCHEMA)


def test_every_config_file_loads() -> None:
    for path in sorted(CONFIGS.glob("*.yaml")):
        load_config(path)


@pytest.mark.slow
def test_every_key_is_settable_with_set() -> None:
    config = load_config()
    for key in leaf_keys(config):
        node = config
        for part in key.split("."):
            node = node[part]
        again = load_config(None, [f"{key}={yaml.safe_dump(node, default_flow_style=True).strip().removesuffix('...').strip()}"])
        assert again == config, key


@pytest.mark.parametrize("override, message", [
    ("verification.threshold_px=abc", r"verification.threshold_px='abc': must be a number >= 1e-06"),
    ("verification.threshold_px=-1", r"verification.threshold_px=-1.0: must be a number >= 1e-06"),
    ("verification=3", r"verification.*is a section of keys"),
    ("matcher.sift.max_keypoints=-5", r"matcher.sift.max_keypoints=-5: must be an integer in \[1, 10000000\]"),
        ("matcher.sift.max_keypoints=100000000000000000000", r"must be an integer in \[1, 10000000\]"),
        ("mapping.num_threads=100000000000000000000", r"mapping.num_threads=.*: must be an integer in \[-1, 1024\]"),
    ("matcher.sift.max_keypoints=1.5", r"must be an integer"),
    ("mapping.multiple_models=maybe", r"mapping.multiple_models='maybe': must be true or false"),
    ("matcher.name=orb", r"matcher.name='orb': must be one of topicfm, sift"),
    ("pairs.strategies=[]", r"pairs.strategies=\[\]: must be a list of"),
    ("verification.confidence=.nan", r"verification.confidence=nan: must be a number in \[0, 1\]"),
])
def test_bad_values_are_refused_naming_key_value_and_what_is_allowed(override: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        load_config(None, [override])


def test_a_file_with_a_bad_value_is_refused_with_its_name(tmp_path: Path) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(f"base: {DEFAULT_CONFIG}\nkeypoints:\n  cell_px: zero\n")
    with pytest.raises(ConfigError, match=r"bad.yaml: keypoints.cell_px='zero'"):
        load_config(path)


class Recorder:
    """Collects the dotted keys read from a wrapped config."""

    def __init__(self) -> None:
        self.read: set[str] = set()


class Tracked(dict):
    """A config section that records every key read from it (``[]``, ``get``, ``in``)."""

    def __init__(self, data: dict, recorder: Recorder, where: str = "") -> None:
        super().__init__({k: Tracked(v, recorder, f"{where}{k}.") if isinstance(v, dict) else v for k, v in data.items()})
        self._recorder, self._where = recorder, where

    def __getitem__(self, key):
        self._recorder.read.add(self._where + str(key))
        return super().__getitem__(key)

    def get(self, key, default=None):
        self._recorder.read.add(self._where + str(key))
        return super().get(key, default)

    def __contains__(self, key) -> bool:
        self._recorder.read.add(self._where + str(key))
        return super().__contains__(key)

    def __deepcopy__(self, memo: dict) -> Tracked:
        return Tracked(copy.deepcopy(dict(self), memo), self._recorder, self._where)


@pytest.mark.slow
def test_every_key_the_pipeline_reads_is_in_the_default_config(tmp_path: Path, monkeypatch) -> None:
    from pipeline.run.runner import run
    from pipeline.sfm import colmap_db, mapper
    from pipeline.synth import make_scene

    for module in (colmap_db, mapper):  # COLMAP's calls in this process, so that their reads are recorded too
        monkeypatch.setattr(module, "run_isolated", lambda fn, args, *rest, **options: fn(*args))
    make_scene(tmp_path / "data", n_images=6, seed=0, size=(320, 240))
    recorder = Recorder()
    config = load_config(None, ["matcher.name=sift", "mapping.num_threads=1", "pairs.strategies=[retrieval,prematch]",
                                "pairs.exhaustive_below=2", "pairs.retrieval.top_k=3"])
    summary = run(tmp_path / "data", tmp_path / "sub.csv", Tracked(config, recorder), tmp_path / "work")
    assert summary.scenes[0].registered >= 3
    known = set(SCHEMA) | {k.rsplit(".", 1)[0] for k in SCHEMA} | {k.split(".")[0] for k in SCHEMA}
    known |= {".".join(k.split(".")[:2]) for k in SCHEMA}
    assert recorder.read, "the recorder saw no reads"
    assert {"pairs.retrieval.top_k", "pairs.prematch.min_inliers", "verification.threshold_px", "run.seed",
            "matcher.name", "matcher.sift", "cameras.focal_prior"} <= recorder.read
    unknown = sorted(recorder.read - known)
    assert not unknown, f"code reads config keys that configs/default.yaml does not have: {unknown}"


def test_a_key_the_user_gave_wins_over_a_profile_even_at_its_default(tmp_path: Path) -> None:
    from pipeline.config import overlay_profile

    assert load_config(None, [])["mapping"]["relaxed_pass"] is True  # the default; the IMC2025 profile turns it off
    assert overlay_profile(load_config(None, []), "imc2025")["mapping"]["relaxed_pass"] is False
    mine = tmp_path / "mine.yaml"
    mine.write_text("mapping:\n  relaxed_pass: true\n")  # set, to the default value
    assert "mapping.relaxed_pass" in load_config(mine, []).given
    assert overlay_profile(load_config(mine, []), "imc2025")["mapping"]["relaxed_pass"] is True
    assert overlay_profile(load_config(None, ["mapping.relaxed_pass=true"]), "imc2025")["mapping"]["relaxed_pass"] is True
    kaggle = load_config("configs/kaggle.yaml", [])  # a base chain: the keys of every file but the default are given
    assert {"matcher.name", "mapping.num_threads", "matcher.topicfm.weights"} <= kaggle.given
    assert "verification.threshold_px" not in kaggle.given
    import copy
    import pickle

    assert copy.deepcopy(kaggle).given == kaggle.given == pickle.loads(pickle.dumps(kaggle)).given


def test_the_schema_is_read_from_the_annotations_of_the_default_config(tmp_path: Path) -> None:
    from pipeline.config import SCHEMA, _Annotation

    assert set(SCHEMA) == set(leaf_keys(load_config(None, [])))  # every key has one, and nothing else does
    assert SCHEMA["pairs.retrieval.top_k"].low == 1 and SCHEMA["pairs.retrieval.top_k"].high == 10_000_000
    assert SCHEMA["matcher.topicfm.max_size"].nullable and SCHEMA["matcher.name"].choices == ("topicfm", "sift", "hloc")
    bad = tmp_path / "bad.yaml"
    bad.write_text("a:\n  b: 1  # no bracket here\n")
    with pytest.raises(ValueError, match="bad.yaml:2: the key a.b has no"):
        _Annotation.read(bad)
    bad.write_text("a: 1  # [integer 1..3]\n")
    with pytest.raises(ValueError, match="is not one of"):
        _Annotation.read(bad)
