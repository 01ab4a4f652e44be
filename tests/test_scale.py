"""Scale: pairs that grow linearly and are computed in blocks, a retrieval vocabulary from a bounded sample,
the partition of a pair graph, mapping in parts (locally and as Ray tasks on a two-node cluster), and the camera
check run only where the grouped model gives a reason to doubt it."""

from __future__ import annotations

import itertools
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from pipeline.config import load_config
from pipeline.metrics.evaluate import evaluate
from pipeline.pairing import retrieval, similarity
from pipeline.run.runner import run
from pipeline.sfm.disjoint_sets import DisjointSets
from pipeline.sfm.partition import partition
from pipeline.stages.cache import done_info
from pipeline.synth import make_scene

FAST = ["matcher.name=sift", "matcher.sift.max_size=640", "matcher.sift.max_keypoints=1500", "mapping.num_threads=1"]
PARTS = ["mapping.partition.above=12", "mapping.partition.max_images=12", "mapping.partition.overlap=4"]


def _kruskal_reference(sim: np.ndarray, edges: set[tuple[int, int]]) -> set[tuple[int, int]]:
    """The components of ``edges`` joined by Kruskal over every pair of the full matrix (the definition)."""
    n = len(sim)
    sets = DisjointSets(range(n))
    for i, j in edges:
        sets.union(i, j)
    added = set()
    for _, i, j in sorted((-sim[i, j], i, j) for i, j in itertools.combinations(range(n), 2)):
        if sets.union(i, j):
            added.add((i, j))
    return added


def test_pairs_in_blocks_equal_those_of_the_whole_matrix(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(0)
    for trial in range(12):
        n, dim = int(rng.integers(8, 60)), int(rng.integers(4, 16))
        desc = rng.normal(size=(n, dim))
        desc[: n // 3, : dim // 2] += 4.0  # three loose clusters: components to join
        desc[n // 3 : 2 * n // 3, dim // 2 :] += 4.0
        desc /= np.linalg.norm(desc, axis=1, keepdims=True)
        sim = desc @ desc.T
        names = [f"{i:03d}.png" for i in range(n)]
        kw = {"top_k": int(rng.integers(1, 4)), "min_similarity": 0.6, "max_extra": int(rng.integers(0, 2)),
              "min_pairs_per_image": 1}
        monkeypatch.setattr(similarity, "BLOCK", 10**6)
        whole = similarity.pairs_from_similarity(names, sim, **kw)
        monkeypatch.setattr(similarity, "BLOCK", int(rng.integers(1, 9)))
        assert similarity.pairs_from_similarity(names, sim, **kw) == whole, trial
        assert similarity.pairs_from_descriptors(names, desc.astype(np.float64), **kw) == whole, trial
        # what joins the components is the maximum spanning forest of the whole matrix
        unjoined = set(similarity.pairs_from_similarity(names, sim, **kw, connect=False))
        index = {name: i for i, name in enumerate(names)}
        edges = {(index[a], index[b]) for a, b in unjoined}
        rows = (lambda s: lambda i0, i1: s[i0:i1])(sim)
        assert similarity.connect_components(rows, n, edges) == _kruskal_reference(sim, edges)
        per_image = max(kw["top_k"] + kw["max_extra"], kw["min_pairs_per_image"])
        assert len(whole) <= per_image * n + n - 1  # linear in N whatever the similarities


def test_the_vocabulary_is_learned_on_a_bounded_sample(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    scene = make_scene(tmp_path / "data", n_images=10, seed=1, size=(160, 120))
    conf = load_config(None, ["pairs.retrieval.max_size=160", "pairs.retrieval.max_keypoints=300"])["pairs"]["retrieval"]
    paths = [scene.image_dir / n for n in scene.names]
    # all images sampled (up to VOCABULARY_IMAGES): the descriptors are those of all descriptors held at once
    local = retrieval.local_descriptors_at(paths, 160, 300)
    centres = retrieval.vocabulary(local, int(conf["vocabulary_size"]))
    held = np.stack([retrieval.vlad(d, centres) for d in local])
    streamed, streamed_centres = retrieval.vlad_descriptors(paths, conf)
    assert np.array_equal(streamed_centres, centres) and np.array_equal(streamed, held)
    # a larger scene than the sample: only the sample's descriptors are held, every image still gets its vector
    monkeypatch.setattr(retrieval, "VOCABULARY_IMAGES", 4)
    sample = retrieval.vocabulary_images(len(paths))
    assert len(sample) == 4 and sample[0] == 0 and sample[-1] == len(paths) - 1
    seen: list[int] = []
    original = retrieval.local_descriptors_at

    def counting(ps: list[Path], size: int, count: int) -> list[np.ndarray]:
        seen.append(len(ps))
        return original(ps, size, count)

    monkeypatch.setattr(retrieval, "local_descriptors_at", counting)
    sampled, sampled_centres = retrieval.vlad_descriptors(paths, conf)
    assert max(seen) == 4 and sum(seen) == len(paths)  # each image extracted once, at most 4 held
    assert sampled.shape == held.shape and np.allclose(np.linalg.norm(sampled, axis=1), 1.0, atol=1e-5)
    sampled_local = [retrieval.local_descriptors_at([paths[i]], 160, 300)[0] for i in sample]
    assert np.array_equal(sampled_centres, retrieval.vocabulary(sampled_local, int(conf["vocabulary_size"])))


def test_a_chain_is_cut_into_overlapping_consecutive_parts() -> None:
    n = 300
    edges = [(i, j, 200.0 - 10 * (j - i)) for i in range(n) for j in range(i + 1, min(n, i + 8))]
    parts = partition(n, edges, max_images=60, overlap=10)
    assert len(parts) >= 5 and all(len(p) <= 60 + 10 for p in parts)
    assert set().union(*map(set, parts)) == set(range(n))
    cores = sorted(parts, key=lambda p: p[0])
    for a, b in zip(cores, cores[1:]):  # each part shares images with the next one along the chain
        assert len(set(a) & set(b)) >= 5
        assert max(a) - min(a) < 100  # a part is one stretch of the chain, not scattered images
    assert partition(n, edges, 60, 10) == parts  # deterministic
    # two separate chains and an image with no pair: the chains are never mixed in one part, the image is left out
    two = edges + [(i + n, j + n, w) for i, j, w in edges]
    parts2 = partition(2 * n + 1, two, max_images=200, overlap=5)
    assert all(max(p) < n or min(p) >= n for p in parts2) and 2 * n not in set().union(*map(set, parts2))


def _connected(nodes: list[int], edges: list[tuple[int, int, float]]) -> bool:
    sets = DisjointSets(nodes)
    inside = set(nodes)
    for i, j, _ in edges:
        if i in inside and j in inside:
            sets.union(i, j)
    return len({sets.find(i) for i in nodes}) == 1


def test_no_linked_image_is_left_out_of_every_part_and_each_part_is_connected() -> None:
    # a hub seen with nine others (a bisection leaves its leaves in pieces of one), then random sparse graphs
    star = [(0, i, 50.0) for i in range(1, 10)]
    assert partition(10, star, max_images=4, overlap=0) == [list(range(10))]
    rng = np.random.default_rng(1)
    for _ in range(30):
        n = int(rng.integers(12, 80))
        edges = [(int(i), int(j), float(rng.integers(15, 300))) for i, j in rng.integers(0, n, size=(2 * n, 2)) if i != j]
        linked = {i for i, j, _ in edges} | {j for _, j, _ in edges}
        parts = partition(n, edges, max_images=int(rng.integers(4, 20)), overlap=0)
        assert set().union(*map(set, parts)) == linked
        assert all(_connected(p, edges) for p in parts)
        assert sum(len(p) for p in parts) == len(linked)  # no overlap asked: each image in one part


def test_the_scale_benchmark_fits_growth_exponents_and_measures_its_process_tree() -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
    import bench_scale

    rows = [{"n": n, "wall_s": 2.0 * n**1.5, "times": {"mapping": 0.1 * n**1.1}, "pairs": 6 * n} for n in (100, 200, 400)]
    assert bench_scale.exponent(rows, lambda r: r["wall_s"]) == pytest.approx(1.5)
    assert bench_scale.exponent(rows, lambda r: r["times"]["mapping"]) == pytest.approx(1.1)
    assert bench_scale.exponent(rows[:1], lambda r: r["wall_s"]) is None
    child = subprocess.Popen([sys.executable, "-c", "import time; x = b'1' * (64 << 20); time.sleep(3)"])
    try:
        time.sleep(1.5)
        alone = bench_scale._tree_rss(child.pid)
        assert alone >= 64 << 20  # the child's touched bytes
        assert bench_scale._tree_rss(os.getpid()) >= alone + (16 << 20)  # this process and its child
    finally:
        child.wait()


def test_the_street_is_deterministic_and_each_view_sees_only_its_neighbours(tmp_path: Path) -> None:
    from pipeline.synth import covisible_pairs

    a = make_scene(tmp_path / "a", n_images=24, seed=3, size=(160, 120), layout="street", scene="st")
    b = make_scene(tmp_path / "b", n_images=24, seed=3, size=(160, 120), layout="street", scene="st")
    assert all((a.image_dir / n).read_bytes() == (b.image_dir / n).read_bytes() for n in a.names)
    index = {n: i for i, n in enumerate(a.names)}
    overlapping = [(index[p], index[q]) for p, q, _ in covisible_pairs(a, min_overlap=0.1)]
    assert overlapping and max(abs(i - j) for i, j in overlapping) <= 16  # 0.5 m a view, ~7 m seen at once
    assert {(i, i + 1) for i in range(23)} <= {(min(i, j), max(i, j)) for i, j in overlapping}
    with pytest.raises(ValueError, match="street layout takes no other option"):
        make_scene(tmp_path / "c", n_images=3, layout="street", cameras=2)


@pytest.fixture(scope="module")
def street(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A rendered street of 36 views at 320x240 (each view overlaps only its neighbours)."""
    root = tmp_path_factory.mktemp("street")
    make_scene(root, n_images=36, seed=0, size=(320, 240), layout="street", scene="street")
    return root


def _registered(work: Path) -> set[str]:
    rec = pycolmap.Reconstruction(str(work / "synthetic" / "street" / "sparse" / "0"))
    return {im.name for im in rec.images.values() if im.has_pose}


@pytest.fixture(scope="module")
def parted_run(street: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The street reconstructed with mapping in parts of 12 images, locally (its work folder; sub.csv in it)."""
    work = tmp_path_factory.mktemp("parted")
    run(street, work / "sub.csv", load_config(None, [*FAST, *PARTS]), work)
    return work


@pytest.mark.slow
def test_mapping_in_parts_registers_the_street_and_skips_the_undoubted_camera_check(street: Path, parted_run: Path) -> None:
    labels, thresholds = street / "train" / "train_labels.csv", street / "train" / "train_thresholds.csv"
    mapped = done_info(parted_run / "synthetic" / "street" / "mapped")
    assert len(mapped["parts"]) >= 3 and all(size <= 12 + 4 for size in mapped["parts"])
    assert len(_registered(parted_run)) == 36
    assert evaluate(labels, thresholds, parted_run / "sub.csv", metric="imc2023")["mean"] >= 0.95
    # one camera, every image registered, the refitted focal lengths agree: no second (per-image) mapping
    assert done_info(parted_run / "synthetic" / "street" / "sparse")["fallback"] == {"kept": "grouped", "doubt": None}
    assert not (parted_run / "synthetic" / "street" / "sparse-per-image").exists()
    # mapping in parts leaves the database as its stage wrote it: a rerun reuses every stage
    again = run(street, parted_run / "again.csv", load_config(None, [*FAST, *PARTS]), parted_run)
    assert set(again.scenes[0].status.values()) == {"cached"}
    assert (parted_run / "again.csv").read_bytes() == (parted_run / "sub.csv").read_bytes()


@pytest.mark.slow
def test_a_part_that_fails_leaves_no_parts_folder_behind(street: Path, parted_run: Path, tmp_path: Path) -> None:
    from pipeline.sfm import mapper

    conf = load_config(None, [*FAST, *PARTS])
    database = tmp_path / "database.db"
    database.write_bytes((parted_run / "synthetic" / "street" / "database.db").read_bytes())
    seen: list[int] = []

    def crashing(jobs: list, timeout: float | None) -> list[dict]:
        seen.append(len(jobs))
        raise RuntimeError("a part crashed")

    with pytest.raises(RuntimeError, match="a part crashed"):
        mapper.run_with_info(conf["mapping"], 0, database, street / "train" / "synthetic" / "street" / "images",
                             tmp_path / "mapped", parts_executor=crashing)
    assert seen and seen[0] >= 3  # the parts were planned and written before the crash
    assert not (tmp_path / "mapped.parts").exists()  # no database copies left
    assert sorted(p.name for p in tmp_path.iterdir() if not p.name.startswith("database.db")) == []


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_parts_mapped_on_a_two_node_ray_cluster_register_what_the_local_run_does(
        street: Path, parted_run: Path, tmp_path: Path) -> None:
    """Two ``ray start`` nodes of one CPU on this machine, joined by the command line in a process of its own (as a
    user runs it): this test process may have started a local Ray instance before (test_ray.py), and Ray keeps its
    authentication mode for the whole process (token, its default for a local instance), which a cluster started
    with RAY_AUTH_MODE=disabled refuses: the joined run's actors were cancelled at once."""
    pytest.importorskip("ray")
    port = _free_port()
    temp = tempfile.mkdtemp(prefix="ray2n", dir="/tmp")  # Ray's socket paths must stay short
    # a stale ~/.ray/auth_token would otherwise turn token authentication on for the second node alone
    env = {**os.environ, "RAY_TMPDIR": temp, "RAY_AUTH_MODE": "disabled", "RAY_USAGE_STATS_ENABLED": "0"}
    start = ["ray", "start", "--num-cpus=1", "--disable-usage-stats"]
    try:
        subprocess.run([*start, "--head", f"--port={port}", "--include-dashboard=false"], env=env, check=True,
                       capture_output=True, timeout=180)
        subprocess.run([*start, f"--address=127.0.0.1:{port}"], env=env, check=True, capture_output=True, timeout=180)
        sets = [*FAST, *PARTS, "run.executor=ray", f"run.ray.address=127.0.0.1:{port}", "run.ray.num_workers=2"]
        cmd = [sys.executable, "-m", "pipeline", "reconstruct", "--data", str(street), "--work", str(tmp_path / "w"),
               "--out", str(tmp_path / "sub.csv")]
        for item in sets:
            cmd += ["--set", item]
        done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=480)
        assert done.returncode == 0, done.stderr[-3000:]
        mapped = done_info(tmp_path / "w" / "synthetic" / "street" / "mapped")
        assert len(mapped["nodes"]) == 2  # the parts ran on both nodes
        assert mapped["parts"] == done_info(parted_run / "synthetic" / "street" / "mapped")["parts"]
        assert _registered(tmp_path / "w") == _registered(parted_run)
        assert (tmp_path / "sub.csv").read_bytes() == (parted_run / "sub.csv").read_bytes()
    finally:
        subprocess.run(["ray", "stop", "--force"], env=env, capture_output=True, timeout=120)
