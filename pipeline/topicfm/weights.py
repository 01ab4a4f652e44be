"""Loading TopicFM checkpoints strictly, with the network widths read from the tensor shapes.

Accepted files: the authors' released PyTorch Lightning checkpoints (``topicfm_fast.ckpt``,
``topicfm_plus.ckpt``: ``{"state_dict": {"matcher.<key>": tensor, ...}, "epoch": ..., ...}``), a
bare state dict saved with torch (``.ckpt``/``.pt``/``.pth``, keys with or without ``matcher.``),
and ``.safetensors``. Torch files are read with ``weights_only=True``; checkpoints that also pickle
training objects need the explicit opt-in ``allow_pickle`` (``matcher.topicfm.allow_pickle``). In a Lightning
checkpoint, entries outside ``state_dict`` (epoch, optimizer states, ...) are ignored, and when
keys carry the ``matcher.`` prefix the keys without it (other sub-modules of the training
module, e.g. the loss) are ignored too. Every remaining key must be exactly a key of the model
and vice versa.
"""

from __future__ import annotations

import logging
import pickle
import re
from pathlib import Path
from typing import Any

import torch

from pipeline.topicfm.model import VARIANTS, TopicFM, default_conf, expected_state_dict_shapes

logger = logging.getLogger(__name__)

PREFIX = "matcher."
RELEASE_HINT = (
    "the released checkpoints are topicfm_fast.ckpt and topicfm_plus.ckpt from the authors' release "
    "(github.com/TruongKhang/TopicFM); point the config key matcher.topicfm.weights (or the weights= "
    "argument) at one of them"
)


class WeightsNotFoundError(FileNotFoundError):
    """The TopicFM weights file does not exist; the message says where the checkpoints come from."""


class CheckpointMismatchError(ValueError):
    """A checkpoint whose keys or shapes do not fit the TopicFM variant expected."""


def read_state_dict(path: str | Path, allow_pickle: bool = False) -> dict[str, torch.Tensor]:
    """Read the model tensors of a checkpoint file, ``matcher.`` prefix removed (see module doc).

    A file that cannot be read raises ``CheckpointMismatchError`` naming it and what is wrong. Torch
    files are read with ``weights_only=True``; a checkpoint that also pickles other objects is refused
    unless ``allow_pickle`` (unpickling runs code from the file: only for checkpoints you trust).
    """
    path = Path(path)
    if path.is_dir():
        raise CheckpointMismatchError(f"{path}: is a folder, not a checkpoint file ({RELEASE_HINT})")
    if not path.is_file():
        raise WeightsNotFoundError(f"TopicFM weights {path} not found: {RELEASE_HINT}")
    if path.suffix != ".safetensors" and not _looks_like_torch_file(path):
        raise CheckpointMismatchError(f"{path}: not a checkpoint (neither a torch zip / pickle file nor .safetensors); "
                                      f"{RELEASE_HINT}")
    if path.suffix == ".safetensors":
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        try:
            raw: Any = load_file(str(path))
        except (SafetensorError, OSError, ValueError) as err:
            raise CheckpointMismatchError(f"{path}: not a readable .safetensors file ({err})") from None
    else:
        try:
            raw = torch.load(path, map_location="cpu", weights_only=True)
        except pickle.UnpicklingError as err:
            if not allow_pickle:
                raise CheckpointMismatchError(
                    f"{path}: holds pickled Python objects besides tensors, and unpickling can run code from the "
                    f"file; if you trust it, set matcher.topicfm.allow_pickle=true ({str(err).splitlines()[0][:100]})"
                ) from None
            logger.warning("%s: loading it with full unpickling (matcher.topicfm.allow_pickle=true)", path)
            try:
                raw = torch.load(path, map_location="cpu", weights_only=False)
            except Exception as err2:  # any failure to unpickle is a broken file
                raise CheckpointMismatchError(f"{path}: not a readable torch checkpoint ({err2})") from None
        except Exception as err:  # torch raises many types (RuntimeError, EOFError, IndexError, ...) for junk
            raise CheckpointMismatchError(f"{path}: not a readable torch checkpoint ({type(err).__name__}: {err})") from None
    if isinstance(raw, dict) and isinstance(raw.get("state_dict"), dict):
        raw = raw["state_dict"]
    if not isinstance(raw, dict) or not all(isinstance(v, torch.Tensor) for v in raw.values()):
        raise CheckpointMismatchError(f"{path}: not a TopicFM state dict or Lightning checkpoint")
    if any(k.startswith(PREFIX) for k in raw):
        ignored = sorted(k for k in raw if not k.startswith(PREFIX))
        if ignored:
            logger.info("%s: ignoring %d non-matcher entries (%s)", path, len(ignored), ", ".join(ignored[:5]))
        return {k[len(PREFIX) :]: v for k, v in raw.items() if k.startswith(PREFIX)}
    return dict(raw)


def _looks_like_torch_file(path: Path) -> bool:
    """Whether the file starts like what ``torch.save`` writes: a zip archive, or a pickle (protocol 2+)."""
    with open(path, "rb") as fh:
        head = fh.read(4)
    return head.startswith(b"PK\x03\x04") or (len(head) >= 2 and head[0] == 0x80 and 2 <= head[1] <= 5)


def _count(state: dict[str, torch.Tensor], prefix: str) -> int:
    """Number of numbered sub-modules ``<prefix>.<n>.`` present in the state dict."""
    pattern = re.compile(re.escape(prefix) + r"\.(\d+)\.")
    found = {int(m.group(1)) for k in state if (m := pattern.match(k))}
    return max(found) + 1 if found else 0


def infer_conf(state: dict[str, torch.Tensor], variant: str | None = None) -> dict[str, Any]:
    """Model configuration for a state dict: widths from tensor shapes, variant from feat_aug layers.

    TopicFM-fast checkpoints hold 2 ``coarse_net.feat_aug`` layers (1 topic transformer),
    TopicFM+ ones 4 (2 topic transformers). A ``variant`` that contradicts the checkpoint raises
    CheckpointMismatchError; a missing shape-carrying key leaves the published default in place
    (the strict key check then reports the key).
    """
    n_aug = _count(state, "coarse_net.feat_aug")
    found = {2: "fast", 4: "plus"}.get(n_aug)
    if variant is not None and variant not in VARIANTS:
        raise ValueError(f"unknown TopicFM variant {variant!r}; choose 'fast' or 'plus'")
    if found is None and variant is None:
        raise CheckpointMismatchError(
            f"cannot tell the TopicFM variant: {n_aug} coarse_net.feat_aug layers (fast has 2, plus 4)"
        )
    if variant is not None and found is not None and found != variant:
        raise CheckpointMismatchError(
            f"variant={variant!r} was asked but the checkpoint is TopicFM-{found} ({n_aug} coarse_net.feat_aug "
            f"layers; fast has 2, plus has 4): use variant={found!r} or the topicfm_{variant}.ckpt checkpoint"
        )
    conf = default_conf(variant or found)

    def dim(key: str, axis: int = 0) -> int | None:
        """Size of ``state[key]`` along ``axis``, or None when the key is absent."""
        return int(state[key].shape[axis]) if key in state else None

    updates = {
        ("fpn", "initial_dim"): dim("backbone.layer0.conv.weight"),
        ("coarse", "n_topics"): dim("coarse_net.seed_tokens"),
        ("coarse", "d_model"): dim("coarse_net.seed_tokens", 1),
        ("fine", "d_model"): dim("fine_net.detector.1.weight", 1),
    }
    for (group, name), value in updates.items():
        if value is not None:
            conf[group][name] = value
    dims = [dim(f"backbone.layer{i}.0.conv.weight") for i in range(1, 5)]
    if all(d is not None for d in dims):
        conf["fpn"]["block_dims"] = dims
    if n_seed := _count(state, "coarse_net.layers"):
        conf["coarse"]["n_seed_layers"] = n_seed
    if n_mixer := _count(state, "fine_net.encoder_layers"):
        conf["fine"]["n_mlp_mixer_blocks"] = n_mixer
    if (n_feats := dim("fine_net.detector.0.mlp1.0.weight")) is not None:
        conf["fine"]["window"] = round(n_feats**0.5)
    return conf


def check_keys(state: dict[str, torch.Tensor], conf: dict[str, Any], source: str) -> None:
    """Raise CheckpointMismatchError listing missing, unexpected and wrongly shaped keys, if any."""
    expected = expected_state_dict_shapes(conf)
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    wrong = sorted(k for k in set(expected) & set(state) if tuple(state[k].shape) != expected[k])
    if missing or unexpected or wrong:
        parts = []
        if missing:
            parts.append(f"missing keys: {', '.join(missing)}")
        if unexpected:
            parts.append(f"unexpected keys: {', '.join(unexpected)}")
        if wrong:
            parts.append(
                "wrong shapes: "
                + ", ".join(f"{k} {tuple(state[k].shape)} != {expected[k]}" for k in wrong)
            )
        raise CheckpointMismatchError(
            f"{source} does not fit TopicFM-{conf['variant']} (expected variant {conf['variant']!r}); "
            + "; ".join(parts)
        )


def load_topicfm(path: str | Path, variant: str | None = None, allow_pickle: bool = False) -> TopicFM:
    """Build a TopicFM in eval mode from a checkpoint file, loading every tensor strictly."""
    state = read_state_dict(path, allow_pickle)
    conf = infer_conf(state, variant)
    check_keys(state, conf, str(path))
    model = TopicFM(conf)
    model.load_state_dict(state, strict=True)
    logger.info(
        "loaded TopicFM-%s from %s (coarse d_model %d, %d topics)",
        conf["variant"],
        path,
        conf["coarse"]["d_model"],
        conf["coarse"]["n_topics"],
    )
    return model.eval()
