"""What this machine's processors do fast, decided once per process: the CPU's model and flags, the
CUDA device and its compute capability, and for each operation the precision and path to take.

Flags decide where they settle the question (no AMX / AVX-512 BF16: bf16 products are emulated and
several times slower than fp32; a GPU with tensor cores: fp16). Where they do not (AVX-512 BF16
without AMX; a GPU without tensor cores), a micro-benchmark of a few milliseconds, run once per
process, decides. Whether a kernel runs at all (torch's oneDNN bf16 convolution needs AVX-512 BW/VL/DQ
or AVX-NE-CONVERT) is found by running it once on a tiny input.

``ONEDNN_MAX_CPU_ISA`` caps what counts as native here as it caps oneDNN itself, so an AMX machine
run with ``ONEDNN_MAX_CPU_ISA=AVX2`` takes the AVX2 machine's decisions (``.ci/run`` does that once).
Every decision is logged once per process, in one line (:func:`log_once`). Tests pretend to be other
machines by replacing the detecting functions (``cpu``, ``cuda``, ``cuda_count``, ``bf16_convolution_runs``,
``fused_conv_gelu_runs`` and the two measurements), which every decision calls.
"""

from __future__ import annotations

import functools
import logging
import os
import platform
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pipeline.infra.failures import ConfigError

logger = logging.getLogger(__name__)

# oneDNN's ISA names (ONEDNN_MAX_CPU_ISA values), lowest first; ALL / DEFAULT mean no cap.
_ONEDNN_ISAS = ("SSE41", "AVX", "AVX2", "AVX2_VNNI", "AVX2_VNNI_2", "AVX512_CORE", "AVX512_CORE_VNNI",
                "AVX512_CORE_BF16", "AVX10_1_512", "AVX512_CORE_FP16", "AVX10_1_512_AMX", "AVX512_CORE_AMX",
                "AVX10_1_512_AMX_FP16", "AVX512_CORE_AMX_FP16")
_BF16_ISA, _AMX_ISA = _ONEDNN_ISAS.index("AVX512_CORE_BF16"), _ONEDNN_ISAS.index("AVX10_1_512_AMX")
_AVX512_ISA = _ONEDNN_ISAS.index("AVX512_CORE")


@dataclass(frozen=True)
class CpuInfo:
    """The CPU's model name and /proc/cpuinfo flags, and the oneDNN ISA cap of this process (if any)."""

    model: str
    flags: frozenset[str]
    isa_cap: str | None = None  # ONEDNN_MAX_CPU_ISA, upper case

    def _allows(self, rank: int) -> bool:
        if self.isa_cap is None or self.isa_cap not in _ONEDNN_ISAS:
            return True
        return _ONEDNN_ISAS.index(self.isa_cap) >= rank

    @property
    def amx(self) -> bool:
        """AMX tile bf16 products (Sapphire Rapids and later Xeons)."""
        return "amx_bf16" in self.flags and self._allows(_AMX_ISA)

    @property
    def avx512_bf16(self) -> bool:
        """AVX-512 BF16 dot products (Cooper Lake, Zen 4 and later)."""
        return "avx512_bf16" in self.flags and self._allows(_BF16_ISA)

    @property
    def native_bf16(self) -> bool:
        """Whether bf16 matrix products run natively (otherwise torch emulates them, ~10x slower than fp32)."""
        return self.amx or self.avx512_bf16

    @property
    def isa_class(self) -> str:
        """The class the benchmarks and docs name: AMX, AVX-512 BF16, AVX-512, AVX2 or older."""
        if self.amx:
            return "AMX"
        if self.avx512_bf16:
            return "AVX-512 BF16"
        if "avx512f" in self.flags and self._allows(_AVX512_ISA):
            return "AVX-512"
        return "AVX2" if "avx2" in self.flags else "pre-AVX2"

    def describe(self) -> str:
        """One line: model, ISA class, the bf16 flags and any cap."""
        cap = f", capped by ONEDNN_MAX_CPU_ISA={self.isa_cap}" if self.isa_cap else ""
        return (f"{self.model} ({self.isa_class}; AMX {'yes' if self.amx else 'no'}, "
                f"AVX-512 BF16 {'yes' if self.avx512_bf16 else 'no'}{cap})")


@dataclass(frozen=True)
class CudaInfo:
    """The first CUDA device: its name, compute capability and memory."""

    name: str
    capability: tuple[int, int]
    memory_gb: float

    @property
    def tensor_cores(self) -> bool:
        """fp16 tensor cores (Volta, compute capability 7.0, and later: T4, A100, H100; not P100)."""
        return self.capability >= (7, 0)

    @property
    def bf16(self) -> bool:
        """Native bf16 arithmetic (Ampere, compute capability 8.0, and later)."""
        return self.capability >= (8, 0)

    def describe(self) -> str:
        """One line: name, compute capability, memory."""
        return f"{self.name} (compute capability {self.capability[0]}.{self.capability[1]}, {self.memory_gb:.0f} GB)"


_LOGGED: set[str] = set()


def _read_cpuinfo() -> tuple[str, frozenset[str]]:
    """The first processor's model name and flags in /proc/cpuinfo (Linux; elsewhere no flags)."""
    model, flags = "", frozenset[str]()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                key, _, value = line.partition(":")
                if key.strip() == "model name" and not model:
                    model = value.strip()
                elif key.strip() == "flags" and not flags:
                    flags = frozenset(value.split())
    except OSError:
        pass
    return model or platform.processor() or platform.machine() or "unknown CPU", flags


@functools.lru_cache(maxsize=1)
def _detected_cpu() -> CpuInfo:
    model, flags = _read_cpuinfo()
    cap = os.environ.get("ONEDNN_MAX_CPU_ISA", "").strip().upper() or None
    if cap in ("ALL", "DEFAULT"):
        cap = None
    if cap is not None and cap not in _ONEDNN_ISAS:
        logger.warning("ONEDNN_MAX_CPU_ISA=%s is not an ISA this pipeline knows; ignored for its decisions", cap)
    return CpuInfo(model, flags, cap)


def cpu() -> CpuInfo:
    """This machine's CPU (flags capped by ``ONEDNN_MAX_CPU_ISA``)."""
    return _detected_cpu()


@functools.lru_cache(maxsize=1)
def _detected_cuda() -> CudaInfo | None:
    import torch

    if not torch.cuda.is_available():
        return None
    props = torch.cuda.get_device_properties(0)
    return CudaInfo(props.name, (props.major, props.minor), props.total_memory / 2**30)


def cuda() -> CudaInfo | None:
    """The first CUDA device, or None without one."""
    return _detected_cuda()


def cuda_count() -> int:
    """Number of CUDA devices (0 without CUDA)."""
    import torch

    return torch.cuda.device_count() if torch.cuda.is_available() else 0


def ray_available() -> bool:
    """Whether Ray (the optional ``ray`` extra) is installed."""
    import importlib.util

    return importlib.util.find_spec("ray") is not None


def _runs(fn: Callable[[], object]) -> bool:
    try:
        fn()
    except (RuntimeError, NotImplementedError):
        return False
    return True


@functools.lru_cache(maxsize=1)
def _bf16_convolution_runs() -> bool:
    import torch
    import torch.nn.functional as F

    x = torch.ones(1, 16, 24, 24).contiguous(memory_format=torch.channels_last).bfloat16()
    w = torch.ones(16, 16, 3, 3).contiguous(memory_format=torch.channels_last).bfloat16()
    return _runs(lambda: F.conv2d(x, w, padding=1))


def bf16_convolution_runs() -> bool:
    """Whether torch runs a bf16 CPU convolution here at all (its oneDNN path refuses some CPUs)."""
    return _bf16_convolution_runs()


@functools.lru_cache(maxsize=4)
def _fused_conv_gelu_runs(dtype_name: str) -> bool:
    import torch

    op = getattr(torch.ops.mkldnn, "_convolution_pointwise", None) if torch.backends.mkldnn.is_available() else None
    if op is None:
        return False
    dtype = getattr(torch, dtype_name)
    x = torch.ones(1, 16, 24, 24).contiguous(memory_format=torch.channels_last).to(dtype)
    w = torch.ones(16, 16, 3, 3).contiguous(memory_format=torch.channels_last).to(dtype)
    b = torch.zeros(16, dtype=dtype)
    return _runs(lambda: op(x, w, b, [1, 1], [1, 1], [1, 1], 1, "gelu", [], "none"))


def fused_conv_gelu_runs(dtype: Any) -> bool:
    """Whether oneDNN's fused convolution + GELU op runs here for ``dtype`` (a torch dtype)."""
    return _fused_conv_gelu_runs(str(dtype).removeprefix("torch."))


def _best_of(fn: Callable[[], object], repeats: int = 5) -> float:
    fn()  # warm-up (allocation, kernel selection)
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


@functools.lru_cache(maxsize=1)
def measure_bf16_products() -> bool:
    """Whether bf16 matrix products beat fp32 here by half (a few milliseconds, measured once per process)."""
    import torch

    gen = torch.Generator().manual_seed(0)
    a, b = torch.rand(512, 128, generator=gen), torch.rand(2048, 128, generator=gen)
    ab, bb = a.bfloat16(), b.bfloat16()
    with torch.inference_mode():
        t32 = _best_of(lambda: torch.mm(a, b.T))
        t16 = _best_of(lambda: torch.mm(ab, bb.T))
    logger.debug("bf16 / fp32 product time on this CPU: %.2f ms / %.2f ms", 1e3 * t16, 1e3 * t32)
    # The bf16 search does reductions the plain path does not: it must win the product clearly.
    return t16 < 0.5 * t32


def bf16_products_faster() -> tuple[bool, str]:
    """Whether bf16 matrix products beat fp32 on this CPU by enough for the bf16 SIFT search, and why."""
    info = cpu()
    if not info.native_bf16:
        return False, f"no native bf16 products on this CPU ({info.isa_class})"
    if info.amx:
        return True, "AMX bf16 products"
    faster = measure_bf16_products()
    return faster, f"AVX-512 BF16, measured {'faster' if faster else 'not faster'} than fp32"


@functools.lru_cache(maxsize=1)
def measure_cuda_fp16() -> bool:
    """Whether fp16 autocast beats fp32 on the CUDA device by 10% (measured once per process)."""
    import torch
    import torch.nn.functional as F

    gen = torch.Generator(device="cuda").manual_seed(0)
    x = torch.rand(1, 64, 184, 240, device="cuda", generator=gen)
    w = torch.rand(64, 64, 3, 3, device="cuda", generator=gen)

    def conv(dtype: torch.dtype) -> Callable[[], object]:
        def step() -> None:
            with torch.autocast("cuda", dtype=dtype, enabled=dtype != torch.float32):
                F.conv2d(x, w, padding=1)
            torch.cuda.synchronize()
        return step

    with torch.inference_mode():
        return _best_of(conv(torch.float16)) < 0.9 * _best_of(conv(torch.float32))


def cuda_fp16_faster() -> tuple[bool, str]:
    """Whether fp16 autocast beats fp32 on the CUDA device, and why."""
    info = cuda()
    if info is None:
        return False, "no CUDA device"
    if info.tensor_cores:
        return True, f"fp16 tensor cores ({info.describe()})"
    faster = measure_cuda_fp16()
    return faster, f"no tensor cores ({info.describe()}), fp16 measured {'faster' if faster else 'not faster'}"


def resolve_device(setting: str, key: str) -> str:
    """``cpu`` or ``cuda`` for a device setting (``auto``: CUDA when present); ConfigError naming ``key``
    when CUDA is asked for but absent."""
    if setting == "auto":
        return "cuda" if cuda() is not None else "cpu"
    if setting == "cuda" and cuda() is None:
        import torch

        build = "a CPU-only build" if torch.version.cuda is None else f"built for CUDA {torch.version.cuda}"
        raise ConfigError(f"{key}=cuda: no CUDA device is available (torch {torch.__version__}, {build}); "
                          f"use {key}=auto or cpu")
    return setting


def sift_search(precision: str, device: str) -> tuple[str, str]:
    """The candidate search SIFT matching takes ('fp32', 'bf16' or 'cuda') for ``matcher.sift.precision``
    on ``device``, and why. Every search gives the same matches; only the speed differs."""
    if device == "cuda":
        return "cuda", f"descriptor products on the GPU, fp32 ({(cuda() or CudaInfo('?', (0, 0), 0)).describe()})"
    if precision == "fp32":
        return "fp32", "matcher.sift.precision=fp32"
    if precision == "bf16":
        info = cpu()
        why = "matcher.sift.precision=bf16" + ("" if info.native_bf16 else
                                               f"; emulated on this CPU ({info.isa_class}), slower than fp32")
        return "bf16", why
    faster, why = bf16_products_faster()
    return ("bf16" if faster else "fp32"), why


def topicfm_precision(precision: str, device: str) -> tuple[str, str]:
    """The precision TopicFM runs in ('fp32', 'bf16' or 'fp16') for ``matcher.topicfm.precision`` on
    ``device``, and why; ConfigError (one line naming the key and what the hardware lacks) for a
    precision this hardware cannot run."""
    key = "matcher.topicfm.precision"
    if device == "cuda":
        info = cuda()
        if precision == "bf16" and info is not None and not info.bf16:
            raise ConfigError(f"{key}=bf16: the GPU {info.describe()} has no bf16 arithmetic (needs compute "
                              "capability 8.0); use fp16, fp32 or auto")
        if precision != "auto":
            return precision, f"{key}={precision}"
        faster, why = cuda_fp16_faster()
        return ("fp16" if faster else "fp32"), why
    if precision == "fp16":
        raise ConfigError(f"{key}=fp16: fp16 autocast is for CUDA devices; on a CPU use bf16, fp32 or auto")
    info = cpu()
    if precision == "bf16":
        if not bf16_convolution_runs():
            raise ConfigError(f"{key}=bf16: torch cannot run bf16 convolutions on this CPU ({info.describe()}; "
                              "its oneDNN path needs AVX-512 BW/VL/DQ or AVX-NE-CONVERT); use fp32 or auto")
        return "bf16", f"{key}=bf16" + ("" if info.native_bf16 else f"; emulated on this CPU ({info.isa_class}), "
                                        "slower than fp32")
    if precision == "fp32":
        return "fp32", f"{key}=fp32"
    if not info.native_bf16:
        return "fp32", f"no native bf16 products on this CPU ({info.isa_class})"
    if not bf16_convolution_runs():
        return "fp32", "torch's bf16 convolution does not run on this CPU"
    return "bf16", f"native bf16 ({info.isa_class})"


def log_once(what: str, choice: str, why: str) -> None:
    """Log one decision (``"SIFT matching: fp32 (no native bf16 ...)"``) the first time it is made."""
    line = f"{what}: {choice} ({why})"
    if line not in _LOGGED:
        _LOGGED.add(line)
        logger.info("%s", line)


def describe() -> str:
    """One line for logs and benchmarks: CPU model and class, torch threads, CUDA device."""
    import torch

    gpu = cuda()
    return (f"CPU {cpu().describe()}, {os.cpu_count()} core(s), {torch.get_num_threads()} torch thread(s); "
            f"CUDA: {gpu.describe() if gpu else 'none'}")
