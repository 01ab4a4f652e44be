"""Configuration: YAML files under configs/, dotted-key overrides from the command line, saved copies.

``configs/default.yaml`` is the one source of the defaults and of what each key may hold: the bracket
that opens each key's comment (``[int 1..count]``, ``[one of a | b]``, ...) is read into :data:`SCHEMA`, so
no key, default or range is written twice. Every value is checked against it before any work starts, and
a key missing from it is unknown. A config file may name a ``base`` file (relative to itself) whose values
it overrides. The loaded config remembers which keys its user gave (in files or ``--set``:
:attr:`Config.given`), so that a profile laid over it (:func:`overlay_profile`) changes only the others,
even where the user set a key to its default value. Overrides, profiles and the time budget's cheaper
levels all change a config one way: :func:`with_values`.
"""

from __future__ import annotations

import copy
import functools
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from pipeline.infra.failures import ConfigError, InputError, shorten
from pipeline.io.atomic import write_text_atomic
from pipeline.io.limits import MAX_CONFIG_BYTES, read_text

_CHECKOUT_CONFIGS = Path(__file__).resolve().parents[1] / "configs"
# From a checkout, configs/; from an installed wheel, the copy packaged as pipeline/configs/.
CONFIG_DIR = _CHECKOUT_CONFIGS if _CHECKOUT_CONFIGS.is_dir() else Path(__file__).resolve().parent / "configs"
DEFAULT_CONFIG = CONFIG_DIR / "default.yaml"

# The named bounds of the annotations: counts of keypoints, pairs, inliers and images; image sides; RANSAC
# iterations; threads; seeds (OpenCV and pycolmap take 32-bit seeds, mapping attempts add up to 19); a week in seconds.
NAMED_BOUNDS: dict[str, float] = {"count": 10_000_000, "side": 1 << 15, "iters": 100_000_000, "threads": 1024,
                                  "seed": 2**31 - 1 - 20, "week": 7 * 24 * 3600.0}


@dataclass(frozen=True)
class Spec:
    """What one config key may hold: a type, an optional range or choice list, whether null is allowed."""

    kind: type | tuple[type, ...]
    low: float | None = None  # inclusive
    high: float | None = None  # inclusive
    choices: tuple[str, ...] | None = None
    nullable: bool = False
    items: tuple[str, ...] | None = None  # for lists: allowed items


class _Annotation:
    """Reading the bracket that opens a key's comment in ``configs/default.yaml`` into a :class:`Spec`."""

    KEY = re.compile(r"^(\s*)([A-Za-z_]\w*):(.*)$")
    BRACKET = re.compile(r"#\s*\[([^\]]*)\]")

    @staticmethod
    def bound(text: str) -> float | None:
        text = text.strip()
        return None if not text else float(NAMED_BOUNDS[text]) if text in NAMED_BOUNDS else float(text)

    @classmethod
    def spec(cls, text: str, where: str) -> Spec:
        kind, _, rest = text.strip().partition(" ")
        nullable = kind.endswith("?")
        kind = kind.rstrip("?")
        if kind == "bool":
            return Spec(bool, nullable=nullable)
        if kind == "text":
            return Spec(str, nullable=nullable)
        if kind == "one" and rest.startswith("of "):
            return Spec(str, choices=tuple(c.strip() for c in rest[3:].split("|")), nullable=nullable)
        if kind == "list" and rest.startswith("of "):
            return Spec(list, items=tuple(c.strip() for c in rest[3:].split("|")), nullable=nullable)
        if kind in ("int", "number") and ".." in rest:
            low, high = rest.split("..")
            return Spec(int if kind == "int" else float, cls.bound(low), cls.bound(high), nullable=nullable)
        raise ValueError(f"{where}: the annotation [{text}] is not one of [bool], [text], [int A..B], [number A..B], "
                         "[one of a | b], [list of a | b] (a ? after the type allows null)")

    @classmethod
    def read(cls, path: Path) -> dict[str, Spec]:
        """The spec of every key of ``path``, from its annotations (ValueError for a key without one)."""
        specs: dict[str, Spec] = {}
        stack: list[tuple[int, str]] = []
        for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
            m = cls.KEY.match(line)
            if not m:
                continue
            indent, key, rest = len(m.group(1)), m.group(2), m.group(3)
            while stack and stack[-1][0] >= indent:
                stack.pop()
            dotted = ".".join([k for _, k in stack] + [key])
            value = rest.split("#", 1)[0]
            if not value.strip():
                stack.append((indent, key))
                continue
            found = cls.BRACKET.search(rest)
            if found is None:
                raise ValueError(f"{path}:{lineno}: the key {dotted} has no [type] annotation")
            specs[dotted] = cls.spec(found.group(1), f"{path}:{lineno}")
        return specs


SCHEMA: dict[str, Spec] = _Annotation.read(DEFAULT_CONFIG)
MATCHERS: tuple[str, ...] = SCHEMA["matcher.name"].choices or ()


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


class Config(dict):
    """A loaded config: its sections, the dotted keys its user gave (in config files other than the default,
    or as ``--set``): :attr:`given`, and of those the ones given on the command line (``--set``, or an
    option such as ``--matcher``): :attr:`asked`. Copies and pickles keep all three."""

    def __init__(self, data: Any = (), given: frozenset[str] | set[str] = frozenset(),
                 asked: frozenset[str] | set[str] = frozenset()) -> None:
        super().__init__(data)
        self.given = frozenset(given)
        self.asked = frozenset(asked)


def given_keys(config: dict) -> frozenset[str]:
    """The keys the user of ``config`` gave (none for a plain dict)."""
    return getattr(config, "given", frozenset())


def asked_keys(config: dict) -> frozenset[str]:
    """The keys the user of ``config`` set on the command line (none for a plain dict)."""
    return getattr(config, "asked", frozenset())


def with_values(config: dict, values: dict[str, Any], given: bool = False) -> Config:
    """``config`` with the dotted keys of ``values`` set (each must exist, with a value the schema allows); the
    one way a config is changed: overrides (``given``: they count as the user's), profiles, the time budget."""
    out = Config(copy.deepcopy(dict(config)), given_keys(config) | (set(values) if given else set()), asked_keys(config))
    for key, value in values.items():
        node = out
        *parents, last = key.split(".")
        for part in parents:
            node = node[part]
        node[last] = check_value(key, value, SCHEMA[key]) if key in SCHEMA else value
    return out


def overlay_profile(config: dict, name: str) -> Config:
    """``config`` with the values of profile ``name`` on every key its user did not give (a key the user set
    keeps the user's value, even where it equals the default)."""
    values = profile(name)
    given = given_keys(config)
    return with_values(config, {k: v for k, v in _leaf_values(values).items() if k not in given})


def _leaf_values(tree: dict) -> dict[str, Any]:
    """Dotted key -> value of every value of a nested config."""
    out: dict[str, Any] = {}
    for key in leaf_keys(tree):
        node: Any = tree
        for part in key.split("."):
            node = node[part]
        out[key] = node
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


def load_config_file(path: str | Path, _chain: tuple[Path, ...] = ()) -> Config:
    """Read a YAML config, resolving its optional ``base`` chain (the default config is the root); a
    chain that comes back to a file it already read is a ConfigError naming the loop. The keys of every
    file of the chain but the default are the given ones."""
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
            return Config(data)
        return Config(deep_merge(defaults(), data), set(leaf_keys(data)))
    base = load_config_file((path.parent / str(base_name)).resolve(), (*_chain, path.resolve()))
    return Config(deep_merge(base, data), base.given | set(leaf_keys(data)))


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


def apply_overrides(config: dict, overrides: list[str]) -> Config:
    """Apply dotted overrides (``section.key=value``, the value read as YAML; the keys count as given); an
    unknown key is an error listing the keys that do exist there."""
    config = Config(copy.deepcopy(dict(config)), given_keys(config), asked_keys(config))
    given, asked = set(config.given), set(config.asked)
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
                keys = set(leaf_keys(value, tuple(parts))) if isinstance(value, dict) else {".".join(parts)}
                given |= keys
                asked |= keys
            else:
                node = node[part]
    config.given = frozenset(given)
    config.asked = frozenset(asked)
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


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> Config:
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
