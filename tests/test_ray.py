"""Pair matching on Ray (``run.executor=ray``): the same matches file and the same submission as the local
executor, exactly-once writes when an actor dies mid-run, and resume from an interrupted run."""

from __future__ import annotations

import collections
import itertools
import logging
import os
import re
from pathlib import Path

import h5py
import numpy as np
import pytest

from pipeline.config import load_config
from pipeline.io.matches_h5 import MATCH_KEYS, MatchesWriter
from pipeline.matchers.provider import MatcherProvider
from pipeline.run.runner import run
from pipeline.stages.matches import match_locally
from pipeline.synth import make_scene

ray = pytest.importorskip("ray")
from pipeline.ray import actors  # noqa: E402
from pipeline.ray import matching as ray_matching  # noqa: E402

pytestmark = pytest.mark.timeout(420)  # never hang: a local Ray instance + two reconstructions at most

FAST = ["matcher.name=sift", "matcher.sift.max_keypoints=1000", "matcher.sift.max_size=640", "mapping.num_threads=1"]
RAY = ["run.executor=ray", "run.ray.num_workers=2", "run.ray.cpus_per_worker=1.0"]


def config(*more: str) -> dict:
    return load_config(None, FAST + list(more))


@pytest.fixture(scope="module", autouse=True)
def ray_session():
    """The tests share one local Ray instance (started by the first ray run); it is shut down at the end."""
    yield
    actors.shutdown()


@pytest.fixture(scope="module")
def scene8(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("scene8")
    make_scene(root, n_images=8, seed=0, size=(320, 240))
    return root


@pytest.fixture(scope="module")
def local_run(scene8: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The local executor's work folder and submission (``sub.csv`` inside it)."""
    work = tmp_path_factory.mktemp("local")
    summary = run(scene8, work / "sub.csv", config(), work / "work")
    assert summary.scenes[0].registered == 8
    return work


def matches_file(work: Path) -> Path:
    return work / "work" / "synthetic" / "box-scene" / "matches.h5"


def read_all(path: Path) -> dict[tuple[str, str], dict[str, np.ndarray]]:
    """Every pair group of a matches file with its arrays (asserting each is marked complete)."""
    out = {}
    with h5py.File(path, "r") as fh:
        for a in fh:
            for b in fh[a]:
                assert fh[a][b].attrs["complete"]
                out[(a, b)] = {k: fh[a][b][k][()] for k in MATCH_KEYS}
    return out


def assert_same_matches(path: Path, reference: Path) -> None:
    got, want = read_all(path), read_all(reference)
    assert sorted(got) == sorted(want)
    for pair in want:
        for k in MATCH_KEYS:
            assert np.array_equal(got[pair][k], want[pair][k]), (pair, k)
    with h5py.File(path, "r") as f1, h5py.File(reference, "r") as f0:
        assert f1.attrs["signature"] == f0.attrs["signature"]


@pytest.mark.slow
def test_ray_executor_gives_the_local_submission_byte_for_byte(scene8: Path, local_run: Path, tmp_path: Path) -> None:
    summary = run(scene8, tmp_path / "sub.csv", config(*RAY), tmp_path / "work")
    scene = summary.scenes[0]
    assert scene.error is None and scene.registered == 8 and scene.pairs_matched == 28
    assert_same_matches(matches_file(tmp_path), matches_file(local_run))
    assert (tmp_path / "sub.csv").read_bytes() == (local_run / "sub.csv").read_bytes()


@pytest.mark.slow
def test_a_killed_actor_loses_no_pair_and_writes_none_twice(scene8: Path, local_run: Path, tmp_path: Path,
                                                              monkeypatch: pytest.MonkeyPatch,
                                                              caplog: pytest.LogCaptureFixture) -> None:
    marker = tmp_path / "died"

    class DyingWorker(actors.PairWorker):  # defined here, so Ray ships it by value to the worker processes
        """The first actor to reach its 4th pair exits its process, once (a crash, an OOM kill or a lost node, as
        the dispatcher sees it)."""

        def match(self, a: str, b: str, blobs: list | None = None) -> tuple[bool, object]:
            if self.calls >= 3 and not marker.exists():
                marker.touch()
                os._exit(1)
            return super().match(a, b, blobs)

    actors.stop_actors()  # a new pool, of dying workers
    monkeypatch.setattr(actors, "RemoteWorker", ray.remote(DyingWorker))
    writes: collections.Counter = collections.Counter()
    original = MatchesWriter.write

    def counting_write(self, a, b, matches, identity=None):
        writes[(a, b)] += 1
        return original(self, a, b, matches, identity)

    monkeypatch.setattr(MatchesWriter, "write", counting_write)
    with caplog.at_level(logging.WARNING, logger="pipeline.ray.matching"):
        summary = run(scene8, tmp_path / "sub.csv", config(*RAY), tmp_path / "work")
    assert re.search(r"matcher worker \d died", caplog.text)  # the crash did happen and was handled
    assert summary.scenes[0].pairs_matched == 28
    assert len(writes) == 28 and set(writes.values()) == {1}, writes
    assert_same_matches(matches_file(tmp_path), matches_file(local_run))
    assert (tmp_path / "sub.csv").read_bytes() == (local_run / "sub.csv").read_bytes()


def _scene_inputs(scene8: Path) -> tuple[Path, list[tuple[str, str]], dict]:
    image_dir = scene8 / "train" / "synthetic" / "box-scene" / "images"
    names = sorted(p.name for p in image_dir.iterdir())
    return image_dir, list(itertools.combinations(names, 2)), config(*RAY)


@pytest.mark.slow
def test_an_interrupted_ray_run_resumes_exactly_and_across_executors(scene8: Path, local_run: Path, tmp_path: Path,
                                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    image_dir, pairs, conf = _scene_inputs(scene8)
    matcher = MatcherProvider(conf).get()
    identities = {n: f"id-{n}" for p in pairs for n in p}
    out = tmp_path / "matches.h5"
    original, calls = MatchesWriter.write, []

    def interrupted_write(self, a, b, matches, identity=None):
        if len(calls) == 6:
            raise KeyboardInterrupt
        calls.append((a, b))
        return original(self, a, b, matches, identity)

    monkeypatch.setattr(MatchesWriter, "write", interrupted_write)
    with pytest.raises(KeyboardInterrupt):
        ray_matching.run(conf["matcher"], image_dir, pairs, out, identities, conf["run"]["ray"], signature=matcher.signature())
    monkeypatch.setattr(MatchesWriter, "write", original)
    assert not out.exists() and out.with_name(out.name + ".partial").exists()
    # the local executor picks up the Ray run's partial file (its 6 pairs, in completion order, plus 4 more)...
    subset = calls + [p for p in pairs if p not in calls][:4]
    assert match_locally(matcher, image_dir, subset, out, identities) == {"matched": 4, "failed": 0, "resumed": 6, "skipped": 0}
    # ...and the Ray executor the local one's, shipping the image bytes through the object store this time
    counts = ray_matching.run(conf["matcher"], image_dir, pairs, out, identities,
                              {**conf["run"]["ray"], "ship_images": True}, signature=matcher.signature())
    assert counts == {"matched": 18, "failed": 0, "resumed": 10, "skipped": 0}
    assert_same_matches(out, matches_file(local_run))


@pytest.mark.slow
def test_an_unreadable_image_fails_its_pairs_as_locally(scene8: Path, tmp_path: Path) -> None:
    image_dir, pairs, conf = _scene_inputs(scene8)
    matcher = MatcherProvider(conf).get()
    broken = tmp_path / "images"
    broken.mkdir()
    for p in image_dir.iterdir():
        (broken / p.name).write_bytes(p.read_bytes())
    (broken / "0003.png").write_bytes(b"not a png")
    local = match_locally(matcher, broken, pairs, tmp_path / "local.h5")
    remote = ray_matching.run(conf["matcher"], broken, pairs, tmp_path / "ray.h5", None, conf["run"]["ray"],
                              signature=matcher.signature())
    assert local == remote == {"matched": 21, "failed": 7, "resumed": 0, "skipped": 0}
    assert_same_matches(tmp_path / "ray.h5", tmp_path / "local.h5")


@pytest.mark.slow
def test_a_worker_with_another_matcher_is_refused(scene8: Path, tmp_path: Path) -> None:
    image_dir, pairs, conf = _scene_inputs(scene8)
    other = MatcherProvider(config("matcher.sift.max_keypoints=500")).get()
    with pytest.raises(RuntimeError, match="different matcher"):
        ray_matching.run(conf["matcher"], image_dir, pairs, tmp_path / "m.h5", None, conf["run"]["ray"],
                         signature=other.signature())


def test_chunks_keep_consecutive_pairs_of_one_first_image() -> None:
    pairs = [("a", "b"), ("a", "c"), ("a", "d"), ("b", "c"), ("a", "e")]
    assert ray_matching.chunk_pairs(pairs, 2) == [[("a", "b"), ("a", "c")], [("a", "d")], [("b", "c")], [("a", "e")]]


def test_executor_keys_are_validated() -> None:
    assert config()["run"]["executor"] == "local" and config()["run"]["ray"]["address"] is None
    with pytest.raises(ValueError, match="run.executor='spark'"):
        load_config(None, ["run.executor=spark"])


@pytest.mark.slow
def test_scenes_in_parallel_give_the_local_submission_byte_for_byte(tmp_path: Path) -> None:
    root = tmp_path / "data"
    for k, name in enumerate(("first", "second", "third")):
        make_scene(root, n_images=6, seed=k, size=(320, 240), dataset="synthetic", scene=name)
    local = run(root, tmp_path / "local.csv", config(), tmp_path / "local-work")
    parallel = run(root, tmp_path / "ray.csv", config("run.executor=ray", "run.ray.parallel_scenes=true"), tmp_path / "ray-work")
    assert [s.key for s in parallel.scenes] == [s.key for s in local.scenes]
    assert [s.registered for s in parallel.scenes] == [s.registered for s in local.scenes] and local.scenes[0].registered >= 5
    assert all(s.status["mapping"] == "computed" and s.status["matches"] == "cached" for s in parallel.scenes)  # in tasks
    assert (tmp_path / "ray.csv").read_bytes() == (tmp_path / "local.csv").read_bytes()
