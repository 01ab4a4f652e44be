"""The hardware module's decisions, both ways on any machine (capabilities forced), and the one-line
errors for precisions and devices the hardware cannot run."""

from __future__ import annotations

import logging
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.config import ConfigError
from pipeline.infra import hardware
from pipeline.matchers.sift import SiftMatcher
from tests.hardware_helpers import forced

REPO = Path(__file__).resolve().parents[1]
AMX = hardware.CpuInfo("test Xeon", frozenset({"avx2", "avx512f", "avx512bw", "avx512_bf16", "amx_bf16"}))
ZEN4 = hardware.CpuInfo("test Zen 4", frozenset({"avx2", "avx512f", "avx512_bf16"}))
AVX2 = hardware.CpuInfo("test EPYC", frozenset({"avx2"}))
T4 = hardware.CudaInfo("Tesla T4", (7, 5), 15.0)
P100 = hardware.CudaInfo("Tesla P100-PCIE-16GB", (6, 0), 16.0)
A100 = hardware.CudaInfo("NVIDIA A100", (8, 0), 40.0)


def test_cpu_classes_and_the_onednn_cap() -> None:
    assert (AMX.isa_class, AMX.native_bf16, AMX.amx) == ("AMX", True, True)
    assert (ZEN4.isa_class, ZEN4.native_bf16, ZEN4.amx) == ("AVX-512 BF16", True, False)
    assert (AVX2.isa_class, AVX2.native_bf16) == ("AVX2", False)
    capped = hardware.CpuInfo(AMX.model, AMX.flags, "AVX2")  # ONEDNN_MAX_CPU_ISA=AVX2 on an AMX machine
    assert (capped.isa_class, capped.native_bf16) == ("AVX2", False)
    assert "capped by ONEDNN_MAX_CPU_ISA=AVX2" in capped.describe()
    assert hardware.CpuInfo(AMX.model, AMX.flags, "AVX512_CORE_BF16").isa_class == "AVX-512 BF16"


def test_the_onednn_cap_is_read_from_the_environment() -> None:
    code = "from pipeline.infra import hardware; c = hardware.cpu(); print(c.isa_cap, c.native_bf16, c.isa_class)"
    env = {"ONEDNN_MAX_CPU_ISA": "avx2", "PATH": "/usr/bin:/bin", "PYTHONPATH": str(REPO)}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True).stdout
    cap, native, isa = out.split()
    assert cap == "AVX2" and native == "False" and isa in ("AVX2", "pre-AVX2")


def test_sift_search_follows_the_hardware() -> None:
    with forced(cpu=AVX2):
        assert hardware.sift_search("auto", "cpu") == ("fp32", "no native bf16 products on this CPU (AVX2)")
        assert hardware.sift_search("bf16", "cpu")[0] == "bf16"  # asked for: runs (emulated, slower)
        assert "emulated" in hardware.sift_search("bf16", "cpu")[1]
    with forced(cpu=AMX):
        assert hardware.sift_search("auto", "cpu") == ("bf16", "AMX bf16 products")
        assert hardware.sift_search("fp32", "cpu")[0] == "fp32"
    for faster, choice in ((True, "bf16"), (False, "fp32")):  # flags do not settle it: the measurement does
        with forced(cpu=ZEN4, bf16_products_faster=faster):
            assert hardware.sift_search("auto", "cpu")[0] == choice
    with forced(cuda=T4):
        assert hardware.sift_search("auto", "cuda")[0] == "cuda"
        assert hardware.resolve_device("auto", "matcher.sift.device") == "cuda"


def test_the_micro_benchmark_answers_on_this_machine() -> None:
    faster, why = hardware.bf16_products_faster()
    assert isinstance(faster, bool) and why
    if not hardware.cpu().native_bf16:
        assert not faster  # settled by the flags, no measurement


def test_topicfm_precision_follows_the_hardware() -> None:
    with forced(cpu=AMX, bf16_convolution=True):
        assert hardware.topicfm_precision("auto", "cpu")[0] == "bf16"
    with forced(cpu=AMX, bf16_convolution=False):  # flags say yes, torch's kernel says no
        assert hardware.topicfm_precision("auto", "cpu")[0] == "fp32"
    with forced(cpu=AVX2, bf16_convolution=True):
        assert hardware.topicfm_precision("auto", "cpu")[0] == "fp32"
    with forced(cuda=T4):
        assert hardware.topicfm_precision("auto", "cuda")[0] == "fp16"
    for faster, choice in ((True, "fp16"), (False, "fp32")):  # P100: no tensor cores, measured
        with forced(cuda=P100, cuda_fp16_faster=faster):
            assert hardware.topicfm_precision("auto", "cuda")[0] == choice
    with forced(cuda=A100):
        assert hardware.topicfm_precision("bf16", "cuda")[0] == "bf16"


@pytest.mark.parametrize(("capabilities", "precision", "device", "message"), [
    ({}, "fp16", "cpu", "matcher.topicfm.precision=fp16: fp16 autocast is for CUDA devices"),
    ({"cuda": T4}, "bf16", "cuda", "matcher.topicfm.precision=bf16: the GPU Tesla T4 (compute capability 7.5"),
    ({"cpu": AVX2, "bf16_convolution": False}, "bf16", "cpu",
     "matcher.topicfm.precision=bf16: torch cannot run bf16 convolutions on this CPU (test EPYC"),
])
def test_precisions_the_hardware_cannot_run_are_one_clear_error(capabilities, precision, device, message) -> None:
    with forced(**capabilities), pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(".", r"\.")):
        hardware.topicfm_precision(precision, device)


def test_cuda_asked_for_without_a_gpu() -> None:
    with forced(cuda=None), pytest.raises(ConfigError, match="matcher.topicfm.device=cuda: no CUDA device"):
        hardware.resolve_device("cuda", "matcher.topicfm.device")
    with forced(cuda=None):
        assert hardware.resolve_device("auto", "matcher.topicfm.device") == "cpu"


def test_both_sift_searches_give_the_same_matches_and_say_which_ran(caplog, monkeypatch) -> None:
    monkeypatch.setattr(hardware, "_LOGGED", set())  # each decision is logged once per process
    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.uniform(0, 255, (600, 800)).astype(np.float32), (0, 0), 2.0)
    image = cv2.normalize(base, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    shifted = np.ascontiguousarray(image[20:580, 30:770])
    out = {}
    with caplog.at_level(logging.INFO, logger="pipeline.infra.hardware"):
        for cpu in (AVX2, AMX):
            with forced(cpu=cpu, cuda=None):
                matcher = SiftMatcher(max_keypoints=3000)
            out[matcher.search] = matcher.match(image, shifted)
            assert matcher.signature() == SiftMatcher(max_keypoints=3000, precision="fp32", device="cpu").signature()
    assert set(out) == {"fp32", "bf16"}
    assert len(out["fp32"]["confidence"]) > 500
    for key in ("keypoints0", "keypoints1"):
        np.testing.assert_array_equal(out["fp32"][key], out["bf16"][key])
    np.testing.assert_allclose(out["fp32"]["confidence"], out["bf16"]["confidence"], rtol=0, atol=1e-3)
    assert "SIFT matching: fp32 (no native bf16 products on this CPU (AVX2))" in caplog.messages
    assert "SIFT matching: bf16 (AMX bf16 products)" in caplog.messages


@pytest.mark.parametrize(("overrides", "message"), [
    (["matcher.topicfm.precision=fp16", "matcher.topicfm.device=cpu"], "fp16 autocast is for CUDA devices"),
    (["matcher.topicfm.device=cuda"], "matcher.topicfm.device=cuda: no CUDA device"),
    (["matcher.name=sift", "matcher.sift.device=cuda"], "matcher.sift.device=cuda: no CUDA device"),
])
@pytest.mark.slow
def test_cli_gives_one_line_and_exit_2(tmp_path: Path, overrides: list[str], message: str) -> None:
    if hardware.cuda() is not None and "no CUDA device" in message:
        pytest.skip("this machine has a CUDA device")
    data = tmp_path / "photos"
    data.mkdir()
    rng = np.random.default_rng(1)
    for k in range(2):
        cv2.imwrite(str(data / f"{k}.png"), rng.integers(0, 255, (64, 80), dtype=np.uint8))
    random_topicfm = ["matcher.topicfm.weights=null", "matcher.topicfm.random_init=true"]
    args = [sys.executable, "-m", "pipeline", "reconstruct", "--data", str(data), "--out", str(tmp_path / "s.csv"),
            "--work", str(tmp_path / "work")]
    for o in random_topicfm + overrides:
        args += ["--set", o]
    proc = subprocess.run(args, capture_output=True, text=True, cwd=REPO)
    assert proc.returncode == 2, proc.stderr
    assert message in proc.stderr
    assert "Traceback" not in proc.stderr
