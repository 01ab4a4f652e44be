"""Pretending to be another machine in tests: the detecting functions of ``pipeline.infra.hardware`` replaced
for the length of a ``with`` block (every decision there calls them)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import pytest

from pipeline.infra import hardware

KNOWN = {"cpu", "cuda", "cuda_count", "bf16_convolution", "fused_conv_gelu", "bf16_products_faster", "cuda_fp16_faster"}


@contextlib.contextmanager
def forced(**values: Any) -> Iterator[None]:
    """Inside the block this machine has the given capabilities: ``cpu`` (CpuInfo), ``cuda`` (CudaInfo or None),
    ``cuda_count``, ``bf16_convolution``, ``fused_conv_gelu``, ``bf16_products_faster``, ``cuda_fp16_faster``
    (what the measurements find)."""
    unknown = set(values) - KNOWN
    if unknown:
        raise TypeError(f"unknown capabilities {sorted(unknown)}")
    with pytest.MonkeyPatch.context() as mp:
        if "cpu" in values:
            mp.setattr(hardware, "cpu", lambda: values["cpu"])
        if "cuda" in values:
            mp.setattr(hardware, "cuda", lambda: values["cuda"])
            count = values.get("cuda_count", 1 if values["cuda"] is not None else 0)
            mp.setattr(hardware, "cuda_count", lambda: int(count))
        if "bf16_convolution" in values:
            mp.setattr(hardware, "bf16_convolution_runs", lambda: bool(values["bf16_convolution"]))
        if "fused_conv_gelu" in values:
            mp.setattr(hardware, "fused_conv_gelu_runs", lambda dtype: bool(values["fused_conv_gelu"]))
        if "bf16_products_faster" in values:
            mp.setattr(hardware, "measure_bf16_products", lambda: bool(values["bf16_products_faster"]))
        if "cuda_fp16_faster" in values:
            mp.setattr(hardware, "measure_cuda_fp16", lambda: bool(values["cuda_fp16_faster"]))
        yield
