"""TopicFM through the whole reconstruction pipeline (the fixture's reduced-width weights)."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest

from pipeline.config import load_config
from pipeline.run.runner import run
from pipeline.stages import STAGES
from pipeline.synth import make_scene

pytestmark = pytest.mark.slow  # end-to-end: runs in CI, not in the fast loop


def test_topicfm_runs_every_stage_with_original_pixel_keypoints(topicfm_fixtures: Path, tmp_path: Path) -> None:
    weights = topicfm_fixtures / "topicfm_fast_small_state_dict.safetensors"
    scene = make_scene(tmp_path / "data", n_images=4, seed=3)
    config = load_config(None, [
        "matcher.name=topicfm", f"matcher.topicfm.weights={weights}", "matcher.topicfm.max_size=320",
        "matcher.topicfm.device=cpu", "matcher.topicfm.match_threshold=0.1",
    ])
    out = tmp_path / "sub.csv"
    summary = run(tmp_path / "data", out, config, work=tmp_path / "work")
    assert summary.matcher == "topicfm" and summary.matcher_fallback is None
    (res,) = summary.scenes
    assert res.error is None and res.pairs == 6 and res.pairs_matched == 6
    assert set(res.status) == set(STAGES)
    work = tmp_path / "work" / "synthetic" / "box-scene"
    matches = work / "matches.h5"
    w, h = scene.size
    n = 0
    with h5py.File(matches) as fh:
        for a in fh:
            for b in fh[a]:
                for key in ("keypoints0", "keypoints1"):
                    kp = fh[a][b][key][()]
                    n += len(kp)
                    assert kp.dtype == np.float32
                    assert (kp >= -0.5).all() and (kp[:, 0] <= w - 0.5).all() and (kp[:, 1] <= h - 0.5).all()
    assert n > 0  # the network (untrained reduced widths) still finds coarse matches at threshold 0.1
    with h5py.File(work / "keypoints.h5") as fh:
        assert fh.attrs["cell_px"] == config["keypoints"]["cell_px"]  # detector-free: merged on the grid
    assert len(out.read_text().splitlines()) == 1 + 4
    summary2 = run(tmp_path / "data", out, config, work=tmp_path / "work")
    assert set(summary2.scenes[0].status.values()) == {"cached"}
