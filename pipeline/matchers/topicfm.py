"""TopicFM-fast / TopicFM+ behind the Matcher interface: resizing, inference and coordinate mapping.

Images are converted to gray, resized so the longest side is ``max_size`` (up or down; each side
rounded to the nearest multiple of 16, at least 16), matched, and the keypoints mapped back to the
ORIGINAL image with separate x/y factors sx = W_orig / W_net, sy = H_orig / H_net and the
pixel-centre convention x_orig = (x_net + 0.5) * sx - 0.5 (the same as the SIFT matcher), so a
pixel centre maps to a pixel centre. ``max_size=None`` feeds the image as is (sides must then be
multiples of 16).

Precision (``precision``): ``fp32``; ``bf16`` (CPU autocast: convolutions and matrix products in
bfloat16, normalisations, the residual stream of the transformer and the coarse matching in
float32); ``fp16`` (the same on CUDA); ``auto``: what :func:`pipeline.infra.hardware.topicfm_precision`
finds fast on this hardware (logged once). A precision the hardware cannot run is a ConfigError
naming the key, raised when the matcher is built. The model is prepared for inference once loaded
(BatchNorm folded into the convolutions, channels_last backbone; fp32 outputs equal the raw
network's to float rounding).
"""

from __future__ import annotations

import logging
from typing import Any

import cv2
import numpy as np
import torch

from pipeline.config import defaults, validate_section
from pipeline.infra import hardware
from pipeline.io.digest import file_sha1
from pipeline.io.images import to_gray
from pipeline.topicfm.model import TopicFM
from pipeline.topicfm.model import default_conf as model_default_conf
from pipeline.topicfm.topic_transformer import image_topic_distribution
from pipeline.topicfm.weights import RELEASE_HINT, load_topicfm

logger = logging.getLogger(__name__)

DIVISOR = 16
_AUTOCAST_DTYPES = {"fp16": torch.float16, "bf16": torch.bfloat16}


# Options and their defaults: the ``matcher.topicfm`` section of configs/default.yaml (documented there).
default_conf: dict[str, Any] = defaults("matcher.topicfm")


def network_size(width: int, height: int, max_size: int | None) -> tuple[int, int]:
    """(width, height) fed to the network: longest side ``max_size``, both sides multiples of 16."""
    if max_size is None:
        if width % DIVISOR or height % DIVISOR:
            raise ValueError(
                f"max_size=None feeds the image as is, so its sides must be divisible by {DIVISOR}; "
                f"got {width}x{height}"
            )
        return width, height
    scale = max_size / max(width, height)
    return (
        max(DIVISOR, round(width * scale / DIVISOR) * DIVISOR),
        max(DIVISOR, round(height * scale / DIVISOR) * DIVISOR),
    )


def to_original(points: torch.Tensor, sx: float, sy: float) -> np.ndarray:
    """Map (N, 2) network-input pixel coordinates to the original image: (x + 0.5) * s - 0.5, float32."""
    xy = points.double().cpu().numpy()
    return ((xy + 0.5) * np.array([sx, sy]) - 0.5).astype(np.float32)


class TopicFMMatcher:
    """Dense TopicFM matcher; see the module docstring for resizing and coordinates."""

    name = "topicfm"
    rotation_invariant = False  # trained on upright images: turned ones are matched upright (pipeline.stages.orientation)

    def __init__(self, **conf: Any) -> None:
        unknown = set(conf) - set(default_conf)
        if unknown:
            raise ValueError(f"unknown TopicFM options {sorted(unknown)}; known: {sorted(default_conf)}")
        self.conf = validate_section("matcher.topicfm", {**default_conf, **conf})  # types, ranges, choices: the schema's
        self.device = torch.device(hardware.resolve_device(str(self.conf["device"]), "matcher.topicfm.device"))
        self.precision, why = hardware.topicfm_precision(str(self.conf["precision"]), self.device.type)
        hardware.log_once("TopicFM", f"{self.precision} on {self.device.type}", why)
        self.model = self._build_model().to(self.device).prepare_for_inference()
        self._weights_digest = file_sha1(self.conf["weights"]) if self.conf["weights"] is not None else None
        self.model.conf["match"]["thr"] = float(self.conf["match_threshold"])

    def _build_model(self) -> TopicFM:
        """Load the checkpoint, or build random published-width weights when explicitly allowed."""
        weights = self.conf["weights"]
        if weights is None:
            if not self.conf["random_init"]:
                raise ValueError(f"TopicFM needs weights (or random_init=True for benchmarks): {RELEASE_HINT}")
            logger.warning("TopicFM-%s with RANDOM weights (random_init=True)", self.conf["variant"])
            with torch.random.fork_rng(devices=[]):  # deterministic, global RNG state untouched
                torch.manual_seed(0)
                return TopicFM(model_default_conf(self.conf["variant"])).eval()
        return load_topicfm(weights, self.conf["variant"], allow_pickle=bool(self.conf["allow_pickle"]))

    def signature(self) -> dict:
        """Every setting that changes the output (the cache key of the matches file)."""
        sig: dict[str, Any] = {
            "name": self.name,
            "variant": self.model.conf["variant"],
            "max_size": self.conf["max_size"],
            "match_threshold": float(self.conf["match_threshold"]),
            "border_rm": self.model.conf["match"]["border_rm"],
            "precision": self.precision,  # the resolved one: fp32 | bf16 | fp16
            "device": self.device.type,
            "widths": {k: self.model.conf[k] for k in ("fpn", "coarse", "fine")},
        }
        weights = self.conf["weights"]
        if weights is None:
            sig["weights"] = "random_init(seed=0)"
        else:
            # The file's content, not its place or time: a copied or re-mounted checkpoint keeps the cache.
            sig["weights_sha1"] = self._weights_digest
        return sig

    def _prepare(self, image: np.ndarray) -> tuple[torch.Tensor, float, float]:
        """Gray, resized (1, 1, h, w) float tensor in [0, 1] and the x/y factors back to the original."""
        gray = to_gray(np.asarray(image))
        if gray.dtype != np.uint8:
            raise ValueError(f"expected a uint8 image, got {gray.dtype}")
        h, w = gray.shape
        nw, nh = network_size(w, h, self.conf["max_size"])
        if (nw, nh) != (w, h):
            interp = cv2.INTER_AREA if nw * nh < w * h else cv2.INTER_LINEAR
            gray = cv2.resize(gray, (nw, nh), interpolation=interp)
        tensor = torch.from_numpy(gray).to(self.device, torch.float32).div_(255.0)[None, None]
        return tensor, w / nw, h / nh

    def _autocast(self) -> torch.autocast:
        """Autocast in the resolved precision (bf16 or fp16), a disabled autocast for fp32."""
        dtype = _AUTOCAST_DTYPES.get(self.precision, torch.float32)
        return torch.autocast(self.device.type, dtype=dtype, enabled=self.precision != "fp32")

    def match(self, image0: np.ndarray, image1: np.ndarray, with_topics: bool = False) -> dict[str, np.ndarray]:
        """Match two images; keypoints in original pixels.

        ``with_topics`` adds the per-cell argmax topic maps of the network input (``topics0``,
        ``topics1``) and this pair's image-level topic distributions (``topic_theta0``,
        ``topic_theta1``), e.g. for :func:`pipeline.topicfm.topic_picture.save_topic_picture`;
        TopicFM-fast does not compute them otherwise.
        """
        t0, sx0, sy0 = self._prepare(image0)
        t1, sx1, sy1 = self._prepare(image1)
        with torch.inference_mode(), self._autocast():
            out = self.model(
                {"image0": t0, "image1": t1}, chunk_size=int(self.conf["chunk_size"]), with_topics=with_topics
            )
        result = {
            "keypoints0": to_original(out["mkpts0_f"], sx0, sy0),
            "keypoints1": to_original(out["mkpts1_f"], sx1, sy1),
            # Coarse-cell positions of the same matches, before the fine refinement.
            "coarse_keypoints0": to_original(out["mkpts0_c"], sx0, sy0),
            "coarse_keypoints1": to_original(out["mkpts1_c"], sx1, sy1),
            "confidence": out["mconf"].float().cpu().numpy().astype(np.float32),
        }
        if with_topics:
            hw0, hw1 = out["hw0_c"].tolist(), out["hw1_c"].tolist()
            prob0, prob1 = out["topic_probs0"].float(), out["topic_probs1"].float()
            result.update(
                {
                    "topics0": prob0[0].argmax(-1).reshape(hw0).cpu().numpy().astype(np.int32),
                    "topics1": prob1[0].argmax(-1).reshape(hw1).cpu().numpy().astype(np.int32),
                    # Image-level topic distributions of this pair (context pooled over both images).
                    "topic_theta0": image_topic_distribution(prob0)[0].cpu().numpy().astype(np.float32),
                    "topic_theta1": image_topic_distribution(prob1)[0].cpu().numpy().astype(np.float32),
                }
            )
        return result

    def image_topics(self, image: np.ndarray) -> np.ndarray:
        """Image-level topic distribution theta (n_topics,) from one backbone + context-pooling pass.

        The image is resized as in ``match``; the topic tokens are pooled against this image's
        coarse features alone; theta = L1-normalised sum over cells of softmax_k(<F_i, T_hat_k> /
        sqrt(C)). Covisibility of images A and B: sum_k theta_A[k] * theta_B[k].
        """
        tensor, _, _ = self._prepare(image)
        with torch.inference_mode(), self._autocast():
            theta = self.model.image_topics(tensor)
        return theta.float().cpu().numpy().astype(np.float32)
