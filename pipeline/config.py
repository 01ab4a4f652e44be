"""Configuration: YAML files under configs/, dotted-key overrides from the command line, saved copies.

Every stage reads its own section (``pairs``, ``matcher``, ``merge``, ``verification``, ``cameras``,
``mapping``); ``configs/default.yaml`` documents every key. A config file may name a ``base`` file
(relative to itself) whose values it overrides.
"""

from __future__ import annotations

import copy
import hashlib
import json
from pathlib import Path
from typing import Any

import yaml

from pipeline.atomic import write_text_atomic

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"
DEFAULT_CONFIG = CONFIG_DIR / "default.yaml"


class ConfigError(ValueError):
    """A config file or override that cannot be used; the message names the file or key."""


def deep_merge(base: dict, override: dict) -> dict:
    """Return ``base`` updated recursively with ``override`` (neither input is modified)."""
    out = copy.deepcopy(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _read_yaml(path: Path) -> dict:
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file does not exist") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: a config file must hold a mapping of sections, got {type(data).__name__}")
    return data


def load_config_file(path: str | Path) -> dict:
    """Read a YAML config, resolving its optional ``base`` chain (the default config is the root)."""
    path = Path(path)
    if not path.exists() and not path.is_absolute() and (CONFIG_DIR / path).exists():
        path = CONFIG_DIR / path
    data = _read_yaml(path)
    base_name = data.pop("base", None)
    if base_name is None:
        if path.name == DEFAULT_CONFIG.name:  # the root of every chain
            return data
        # From a checkout, configs/default.yaml; from an installed wheel, the default.yaml beside this file.
        base = load_config_file(DEFAULT_CONFIG if DEFAULT_CONFIG.exists() else path.parent / DEFAULT_CONFIG.name)
    else:
        base = load_config_file((path.parent / base_name).resolve())
    return deep_merge(base, data)


def parse_override(text: str) -> tuple[list[str], Any]:
    """Parse ``section.key=value`` (value read as YAML) into a key path and a value."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} must look like section.key=value")
    key, raw = text.split("=", 1)
    parts = [p for p in key.strip().split(".") if p]
    if not parts:
        raise ConfigError(f"override {text!r} has an empty key")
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
                where = ".".join(parts[:i]) or "<top level>"
                known = ", ".join(sorted(node)) if isinstance(node, dict) else "(not a section)"
                raise ConfigError(f"override {text!r}: no key {part!r} in {where}; known keys: {known}")
            if i == len(parts) - 1:
                node[part] = value
            else:
                node = node[part]
    return config


CHOICES = {
    ("matcher", "name"): ("topicfm", "sift"),
    ("matcher", "topicfm", "variant"): ("fast", "plus"),
    ("mapping", "method"): ("incremental", "global"),
}
PAIR_STRATEGIES = ("exhaustive", "retrieval", "prematch", "topics")


def _unknown_keys(config: dict, reference: dict, where: tuple[str, ...] = ()) -> list[str]:
    out = []
    for key, value in config.items():
        if key not in reference:
            out.append(".".join((*where, key)))
        elif isinstance(value, dict) and isinstance(reference[key], dict):
            out += _unknown_keys(value, reference[key], (*where, key))
    return out


def validate_config(config: dict, reference: dict, source: str) -> None:
    """Refuse keys the default config does not have and values outside their documented choices."""
    unknown = _unknown_keys(config, reference)
    if unknown:
        raise ConfigError(f"{source}: unknown config key(s) {', '.join(unknown)} (see configs/default.yaml)")
    for keys, allowed in CHOICES.items():
        node = config
        for k in keys:
            node = node.get(k) if isinstance(node, dict) else None
        if node is not None and node not in allowed:
            raise ConfigError(f"{source}: {'.'.join(keys)} must be one of {', '.join(allowed)}, got {node!r}")
    strategies = config.get("pairs", {}).get("strategies") or []
    bad = [s for s in (strategies if isinstance(strategies, list) else [strategies]) if s not in PAIR_STRATEGIES]
    if bad or not isinstance(strategies, list):
        raise ConfigError(f"{source}: pairs.strategies must be a list of {', '.join(PAIR_STRATEGIES)}, got {strategies!r}")


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> dict:
    """Load a config file (default: configs/default.yaml), apply command-line overrides, validate."""
    path = Path(path) if path else DEFAULT_CONFIG
    config = load_config_file(path)
    root = DEFAULT_CONFIG if DEFAULT_CONFIG.exists() else path.parent / DEFAULT_CONFIG.name
    validate_config(config, _read_yaml(root), str(path))
    config = apply_overrides(config, overrides or [])
    validate_config(config, _read_yaml(root), "command-line override")
    return config


def save_config(config: dict, path: str | Path) -> None:
    """Write the resolved config as YAML, atomically."""
    write_text_atomic(path, yaml.safe_dump(config, sort_keys=False))


def config_hash(*parts: Any) -> str:
    """A short stable hash of JSON-serialisable values (used to key cached stage outputs)."""
    blob = json.dumps(parts, sort_keys=True, default=str).encode()
    return hashlib.sha1(blob).hexdigest()[:10]
