"""Configuration: YAML files under configs/, dotted-key overrides from the command line, saved copies.

``configs/default.yaml`` is the one source of defaults: it documents every key, and code reads
defaults from it (``defaults("matcher.sift")``) instead of repeating them. ``SCHEMA`` below is the one
place that says what each key may hold (type, range, choices); every value is checked against it
before any work starts, and a key missing from it is unknown. A config file may name a ``base`` file
(relative to itself) whose values it overrides.
"""

from __future__ import annotations

import copy
import functools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from pipeline.atomic import write_text_atomic
from pipeline.failures import InputError
from pipeline.io.limits import MAX_CONFIG_BYTES, read_text, shorten

_CHECKOUT_CONFIGS = Path(__file__).resolve().parents[1] / "configs"
# From a checkout, configs/; from an installed wheel, the copy packaged as pipeline/configs/.
CONFIG_DIR = _CHECKOUT_CONFIGS if _CHECKOUT_CONFIGS.is_dir() else Path(__file__).resolve().parent / "configs"
DEFAULT_CONFIG = CONFIG_DIR / "default.yaml"

MAX_SEED = 2**31 - 1 - 20  # OpenCV and pycolmap take 32-bit seeds; mapping attempts add up to 19
# Upper bounds of the integer keys (every integer has one, so a huge value is a config error, not a crash deep in
# OpenCV or COLMAP): counts of keypoints, pairs, inliers and images; image sides; RANSAC iterations; threads.
MAX_COUNT = 10_000_000
MAX_SIDE = 1 << 15
MAX_ITERS = 100_000_000
MAX_THREADS = 1024
MATCHERS = ("topicfm", "sift", "hloc")
CAMERA_MODES = ("auto", "per_size", "per_image")
PAIR_STRATEGIES = ("exhaustive", "retrieval", "prematch", "topics", "file")


class ConfigError(InputError):
    """A config file or override that cannot be used; the message names the file or key."""


@dataclass(frozen=True)
class Spec:
    """What one config key may hold: a type, an optional range or choice list, whether null is allowed."""

    kind: type | tuple[type, ...]
    low: float | None = None  # inclusive
    high: float | None = None  # inclusive
    choices: tuple[str, ...] | None = None
    nullable: bool = False
    items: tuple[str, ...] | None = None  # for lists: allowed items


def _int(low: float | None = None, high: float | None = None, nullable: bool = False) -> Spec:
    return Spec(int, low, high, nullable=nullable)


def _num(low: float | None = None, high: float | None = None) -> Spec:
    return Spec(float, low, high)


BOOL, PATH = Spec(bool), Spec(str, nullable=True)

SCHEMA: dict[str, Spec] = {
    "pairs.strategies": Spec(list, items=PAIR_STRATEGIES),
    "pairs.exhaustive_below": _int(0, MAX_COUNT),
    "pairs.retrieval.top_k": _int(1, MAX_COUNT),
    "pairs.retrieval.min_similarity": _num(-1.0, 1.0),
    "pairs.retrieval.max_extra": _int(0, MAX_COUNT),
    "pairs.retrieval.min_pairs_per_image": _int(0, MAX_COUNT),
    "pairs.retrieval.vocabulary_size": _int(1, 4096),
    "pairs.retrieval.max_size": _int(32, MAX_SIDE),
    "pairs.retrieval.max_keypoints": _int(1, MAX_COUNT),
    "pairs.retrieval.query_expansion": _int(0, MAX_COUNT),
    "pairs.retrieval.connect": BOOL,
    "pairs.prematch.max_size": _int(32, MAX_SIDE),
    "pairs.prematch.max_keypoints": _int(1, MAX_COUNT),
    "pairs.prematch.min_inliers": _int(8, MAX_COUNT),
    "pairs.prematch.threshold_px": _num(1e-6),
    "pairs.prematch.max_iters": _int(1, MAX_ITERS),
    "pairs.topics.top_k": _int(1, MAX_COUNT),
    "pairs.file": PATH,
    "matcher.name": Spec(str, choices=MATCHERS),
    "matcher.topicfm.weights": PATH,
    "matcher.topicfm.variant": Spec(str, choices=("fast", "plus")),
    "matcher.topicfm.max_size": _int(16, MAX_SIDE, nullable=True),
    "matcher.topicfm.match_threshold": _num(0.0, 1.0),
    "matcher.topicfm.device": Spec(str, choices=("auto", "cpu", "cuda")),
    "matcher.topicfm.random_init": BOOL,
    "matcher.topicfm.chunk_size": _int(1, MAX_COUNT),
    "matcher.topicfm.allow_pickle": BOOL,
    "matcher.topicfm.precision": Spec(str, choices=("auto", "fp32", "fp16", "bf16")),
    "matcher.hloc.features": PATH,
    "matcher.hloc.matches": PATH,
    "matcher.sift.max_size": _int(32, MAX_SIDE, nullable=True),
    "matcher.sift.max_keypoints": _int(1, MAX_COUNT),
    "matcher.sift.root_sift": BOOL,
    "matcher.sift.upright": BOOL,
    "matcher.sift.ratio": _num(1e-6, 1.0),
    "matcher.sift.mutual": BOOL,
    "matcher.sift.contrast_threshold": _num(0.0),
    "matcher.sift.clahe": _num(0.0, 40.0),
    "matcher.sift.precision": Spec(str, choices=("auto", "fp32", "bf16")),
    "matcher.sift.device": Spec(str, choices=("auto", "cpu", "cuda")),
    "orientation.detect": BOOL,
    "orientation.max_size": _int(32, MAX_SIDE),
    "orientation.max_keypoints": _int(1, MAX_COUNT),
    "orientation.threshold_px": _num(1e-6),
    "orientation.min_inliers": _int(8, MAX_COUNT),
    "orientation.min_agreement": _num(0.25, 1.0),
    "keypoints.cell_px": _num(1e-6),
    "verification.threshold_px": _num(1e-6),
    "verification.scale_threshold": BOOL,
    "verification.confidence": _num(0.0, 1.0),
    "verification.max_iters": _int(1, MAX_ITERS),
    "verification.min_inliers": _int(8, MAX_COUNT),
    "cameras.model": Spec(str, choices=("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")),
    "cameras.mode": Spec(str, choices=CAMERA_MODES),
    "cameras.fallback_per_image": BOOL,
    "cameras.fallback_error_ratio": _num(1.0),
    "cameras.focal_prior": _num(1e-3),
    "mapping.method": Spec(str, choices=("incremental", "global")),
    "mapping.min_model_size": _int(2, MAX_COUNT),
    "mapping.multiple_models": BOOL,
    "mapping.num_threads": _int(-1, MAX_THREADS),
    "mapping.min_num_matches": _int(1, MAX_COUNT),
    "mapping.init_min_num_inliers": _int(1, MAX_COUNT),
    "mapping.abs_pose_min_num_inliers": _int(1, MAX_COUNT),
    "mapping.attempts": _int(1, 20),
    "mapping.merge_models": BOOL,
    "mapping.merge.min_inliers": _int(3, MAX_COUNT),
    "mapping.merge.max_relative_error": _num(0.0001, 1.0),
    "mapping.relaxed_pass": BOOL,
    "mapping.relaxed.abs_pose_min_num_inliers": _int(3, MAX_COUNT),
    "mapping.relaxed.abs_pose_min_inlier_ratio": _num(0.0, 1.0),
    "mapping.relaxed.abs_pose_max_error": _num(0.1),
    "mapping.relaxed.max_reg_trials": _int(1, 1000),
    "mapping.final_ba": BOOL,
    "mapping.principal_point.mode": Spec(str, choices=("centre", "where_determined", "always")),
    "mapping.principal_point.max_sigma": _num(0.0, 1.0),
    "mapping.principal_point.min_images": _int(2, MAX_COUNT),
    "imc2025.min_cluster_size": _int(1, MAX_COUNT),
    "imc2025.split_components": BOOL,
    "run.seed": _int(0, MAX_SEED),
    "run.colmap_log_level": _int(0, 3),
    "run.colmap_timeout_s": Spec(float, 1.0, 7 * 24 * 3600.0, nullable=True),
    "run.executor": Spec(str, choices=("local", "ray")),
    "run.ray.address": PATH,
    "run.ray.num_workers": _int(1, MAX_THREADS),
    "run.ray.gpus_per_worker": _num(0.0),
    "run.ray.parallel_scenes": BOOL,
    "run.ray.cpus_per_worker": _num(0.0),
    "run.ray.ship_images": BOOL,
    "run.ray.chunk_pairs": _int(1, MAX_COUNT),
    "run.ray.inflight_per_worker": _int(1, 1024),
    "run.ray.max_restarts": _int(0, 1000),
    "run.ray.start_timeout_s": _num(1.0, 7 * 24 * 3600.0),
    "run.ray.stall_timeout_s": _num(1.0, 7 * 24 * 3600.0),
    "fmatrix.threshold_px": _num(1e-6),
    "fmatrix.confidence": _num(0.0, 1.0),
    "fmatrix.max_iters": _int(1, MAX_ITERS),
}


# Keys that existed once: a config that still sets one gets this hint instead of a bare "unknown key".
RETIRED: dict[str, str] = {
    "matcher.topicfm.fp16": "use matcher.topicfm.precision (auto | fp32 | fp16 | bf16; auto picks fp16 on GPUs with "
                            "tensor cores)",
    "merge.cell_px": "renamed keypoints.cell_px (the keypoints stage's merge grid; mapping.merge is model merging)",
    "mapping.seed": "use run.seed (one seed for the whole run)",
    "mapping.ba_refine_principal_point": "use mapping.principal_point.mode: always",
    "mapping.principal_point.refine": "use mapping.principal_point.mode (centre | where_determined | always)",
    "mapping.merge.min_num_matches": "removed: merging uses every verified pair of the database "
                                     "(verification.min_inliers decides which pairs are there)",
    "mapping.relaxed.min_num_matches": "removed: the relaxed pass uses every verified pair of the database "
                                       "(verification.min_inliers decides which pairs are there)",
    "imc2025.min_model_size": "use mapping.min_model_size (configs/profiles/imc2025.yaml sets it for IMC2025 datasets)",
}


PROFILE_DIR = CONFIG_DIR / "profiles"


def profile(name: str) -> dict:
    """The settings ``configs/profiles/<name>.yaml`` lays over a config (e.g. ``imc2025`` for IMC2025
    datasets), checked against the schema (a key it names must exist, with a value it allows)."""
    data = _read_yaml(PROFILE_DIR / f"{name}.yaml")
    for key in leaf_keys(data):
        if key not in SCHEMA:
            raise ConfigError(f"{PROFILE_DIR / (name + '.yaml')}: unknown config key {key}")
        node = data
        *parents, last = key.split(".")
        for part in parents:
            node = node[part]
        node[last] = check_value(key, node[last], SCHEMA[key])
    return data


def overlay_profile(config: dict, name: str) -> dict:
    """``config`` with the values of profile ``name`` on every key the config leaves at its default."""
    out = copy.deepcopy(config)
    values = profile(name)
    for key in leaf_keys(values):
        *parents, last = key.split(".")
        node, given, default = out, values, defaults()
        for part in parents:
            node, given, default = node[part], given[part], default[part]
        if node[last] == default[last]:
            node[last] = given[last]
    return out


def deep_merge(base: dict, override: dict) -> dict:
    """Return ``base`` updated recursively with ``override`` (neither input is modified)."""
    out = copy.deepcopy(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


MAX_CONFIG_NODES = 100_000  # values, keys and sections of one config file (the default has a few hundred)


def _count_nodes(tree: Any, path: Path) -> None:
    """ConfigError when ``tree`` holds more than MAX_CONFIG_NODES nodes (YAML aliases can make a few lines
    stand for billions of them)."""
    stack, seen = [tree], 0
    while stack:
        node = stack.pop()
        seen += 1
        if seen > MAX_CONFIG_NODES:
            raise ConfigError(f"{path}: more than {MAX_CONFIG_NODES} values: not a config file")
        if isinstance(node, dict):
            stack.extend(node.values())
        elif isinstance(node, list):
            stack.extend(node)


def _read_yaml(path: Path) -> dict:
    try:
        data = yaml.safe_load(read_text(path, MAX_CONFIG_BYTES, "config file")) or {}
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file does not exist") from None
    except InputError as exc:
        raise ConfigError(str(exc)) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read config file: {exc}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {shorten(exc, 400)}") from None
    except RecursionError:
        raise ConfigError(f"{path}: nested too deeply to be a config file") from None
    _count_nodes(data, path)
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: a config file must hold a mapping of sections, got {type(data).__name__}")
    return data


@functools.lru_cache(maxsize=1)
def _default_tree() -> dict:
    return _read_yaml(DEFAULT_CONFIG)


def defaults(section: str | None = None) -> dict:
    """A copy of the default config, or of one dotted section of it (e.g. ``"matcher.sift"``)."""
    node: Any = _default_tree()
    for part in (section.split(".") if section else []):
        node = node[part]
    return copy.deepcopy(node)


def load_config_file(path: str | Path, _chain: tuple[Path, ...] = ()) -> dict:
    """Read a YAML config, resolving its optional ``base`` chain (the default config is the root); a
    chain that comes back to a file it already read is a ConfigError naming the loop."""
    path = Path(path)
    if not path.exists() and not path.is_absolute() and (CONFIG_DIR / path).exists():
        path = CONFIG_DIR / path
    if path.resolve() in _chain:
        loop = " -> ".join(str(p) for p in (*_chain, path.resolve()))
        raise ConfigError(f"{path}: its base: chain comes back to itself ({loop})")
    data = _read_yaml(path)
    base_name = data.pop("base", None)
    if base_name is None:
        if path.resolve() == DEFAULT_CONFIG.resolve():  # the root of every chain
            return data
        return deep_merge(defaults(), data)
    return deep_merge(load_config_file((path.parent / str(base_name)).resolve(), (*_chain, path.resolve())), data)


def parse_override(text: str) -> tuple[list[str], Any]:
    """Parse ``section.key=value`` (value read as YAML) into a key path and a value."""
    if "=" not in text:
        raise ConfigError(f"override {shorten(repr(text))} must look like section.key=value")
    key, raw = text.split("=", 1)
    parts = [p for p in key.strip().split(".") if p]
    if not parts:
        raise ConfigError(f"override {shorten(repr(text))} has an empty key")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError:
        value = raw
    return parts, value


def apply_overrides(config: dict, overrides: list[str]) -> dict:
    """Apply dotted overrides; an unknown key is an error listing the keys that do exist there."""
    config = copy.deepcopy(config)
    for text in overrides:
        parts, value = parse_override(text)
        node = config
        for i, part in enumerate(parts):
            if not isinstance(node, dict) or part not in node:
                if ".".join(parts) in RETIRED:
                    raise ConfigError(f"override {shorten(repr(text))}: {'.'.join(parts)} no longer exists: {RETIRED['.'.join(parts)]}")
                where = ".".join(parts[:i]) or "<top level>"
                known = ", ".join(sorted(node)) if isinstance(node, dict) else "(not a section)"
                raise ConfigError(f"override {shorten(repr(text))}: no key {shorten(repr(part))} in {where}; known keys: {known}")
            if i == len(parts) - 1:
                if isinstance(node[part], dict) and not isinstance(value, dict):
                    raise ConfigError(f"override {shorten(repr(text))}: {'.'.join(parts)} is a section of keys "
                                      f"({', '.join(sorted(node[part]))}), not a value")
                node[part] = value
            else:
                node = node[part]
    return config


def leaf_keys(tree: dict, where: tuple[str, ...] = ()) -> list[str]:
    """Dotted names of every value (non-section) in a nested config."""
    out = []
    for key, value in tree.items():
        if isinstance(value, dict):
            out += leaf_keys(value, (*where, str(key)))
        else:
            out.append(".".join((*where, str(key))))
    return out


def _sections(tree: dict, where: tuple[str, ...] = ()) -> set[str]:
    out = set()
    for key, value in tree.items():
        if isinstance(value, dict):
            name = ".".join((*where, str(key)))
            out |= {name} | _sections(value, (*where, str(key)))
    return out


def _describe(spec: Spec) -> str:
    if spec.choices:
        what = f"one of {', '.join(spec.choices)}"
    elif spec.kind is list:
        what = f"a list of {', '.join(spec.items or ())}"
    else:
        what = {int: "an integer", float: "a number", bool: "true or false", str: "a string"}[spec.kind]  # type: ignore[index]
        fmt = (lambda v: str(int(v))) if spec.kind is int else (lambda v: f"{v:g}")
        if spec.low is not None and spec.high is not None:
            what += f" in [{fmt(spec.low)}, {fmt(spec.high)}]"
        elif spec.low is not None:
            what += f" >= {fmt(spec.low)}"
    return what + (" or null" if spec.nullable else "")


def check_value(key: str, value: Any, spec: Spec) -> Any:
    """Return ``value`` (ints accepted where numbers are) if ``spec`` allows it, else raise ConfigError."""
    ok = True
    if value is None:
        ok = spec.nullable
    elif spec.kind is bool:
        ok = isinstance(value, bool)
    elif spec.kind is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif spec.kind is float:
        if isinstance(value, str):  # YAML 1.1 reads 1e-3 (no dot) as a string
            try:
                value = float(value)
            except ValueError:
                pass
        try:
            ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
        except OverflowError:  # an integer too large for a float
            ok = False
        value = float(value) if ok else value
    elif spec.kind is str:
        ok = isinstance(value, str) and (spec.choices is None or value in spec.choices)
    elif spec.kind is list:
        ok = isinstance(value, list) and bool(value) and all(v in (spec.items or ()) for v in value)
    if ok and value is not None and spec.kind in (int, float):
        ok = (spec.low is None or value >= spec.low) and (spec.high is None or value <= spec.high)
    if not ok:
        raise ConfigError(f"{key}={shorten(repr(value))}: must be {_describe(spec)}")
    return value


def _check_tree(tree: dict, source: str, prefix: str = "") -> None:
    """Check the keys of ``SCHEMA`` under ``prefix`` in ``tree`` (a whole config, or one section placed at
    its path): unknown keys, missing keys, types, ranges and choices; numbers are normalised in place."""
    where = f"{source}: " if source else ""
    sections = _sections(defaults())
    unknown = [k for k in leaf_keys(tree) if k not in SCHEMA and k not in sections]
    retired = [k for k in unknown if k in RETIRED]
    if retired:
        raise ConfigError(f"{where}{retired[0]} no longer exists: {RETIRED[retired[0]]}")
    if unknown:
        raise ConfigError(f"{where}unknown config key(s) {', '.join(unknown)} (see configs/default.yaml)")
    for key, spec in SCHEMA.items():
        if not key.startswith(prefix):
            continue
        node = tree
        *parents, last = key.split(".")
        for p in parents:
            node = node.get(p) if isinstance(node, dict) else None
            if not isinstance(node, dict):
                raise ConfigError(f"{where}section {'.'.join(parents)} is missing or not a mapping of keys")
        if last not in node:
            raise ConfigError(f"{where}key {key} is missing")
        try:
            node[last] = check_value(key, node[last], spec)
        except ConfigError as exc:
            raise ConfigError(f"{where}{exc}") from None


def validate_config(config: dict, source: str) -> dict:
    """Check every key against ``SCHEMA`` (unknown keys, missing keys, types, ranges, choices); return it.

    Numbers given as integers where a float is expected are converted, so the saved config and the
    cache keys do not depend on how a value was typed.
    """
    _check_tree(config, source)
    return config


def validate_section(section: str, conf: dict) -> dict:
    """Check one section given from Python (e.g. ``"pairs"``) as ``validate_config`` checks a whole
    config; return it unchanged."""
    tree: dict = {}
    node = tree
    *parents, last = section.split(".")
    for p in parents:
        node = node.setdefault(p, {})
    node[last] = copy.deepcopy(conf)
    _check_tree(tree, "", section + ".")
    return conf


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> dict:
    """Load a config file (default: configs/default.yaml), apply command-line overrides, validate it all."""
    path = Path(path) if path else DEFAULT_CONFIG
    config = validate_config(load_config_file(path), str(path))
    if not overrides:
        return config
    return validate_config(apply_overrides(config, overrides), "command-line override")


def save_config(config: dict, path: str | Path) -> None:
    """Write the resolved config as YAML, atomically."""
    def plain(node: Any) -> Any:
        return {k: plain(v) for k, v in node.items()} if isinstance(node, dict) else node

    write_text_atomic(path, yaml.safe_dump(plain(config), sort_keys=False))
