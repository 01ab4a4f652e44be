"""The docs name only what exists: every module path, file and config key they cite, and no machine paths."""

from __future__ import annotations

import importlib
import importlib.util
import json
import re
from pathlib import Path

import pytest

from pipeline.cli import COMMANDS
from pipeline.config import leaf_keys, load_config

REPO = Path(__file__).resolve().parents[1]
DOCS = sorted([REPO / "README.md", REPO / "bench" / "README.md", *(REPO / "docs").glob("*.md")])
CODE = re.compile(r"`([^`\n]+)`")
KEYS = leaf_keys(load_config(None, []))
SECTIONS = {k.split(".")[0] for k in KEYS}
FILE_TYPES = {"txt", "json", "h5", "db", "csv", "yaml", "png", "html", "ply", "bin", "md", "ipynb"}
# Paths of this machine or of the people who wrote the docs; Kaggle's /kaggle/... paths are the product's.
MACHINE_PATH = re.compile(r"(?<![\w.])/(?:work|root|home|Users|mnt/data)/|(?<![\w.])/tmp/(?!pipeline-work\b|ray/session_latest)")


def _spans(path: Path) -> list[str]:
    return CODE.findall(path.read_text(encoding="utf-8"))


def _expand(span: str) -> list[str]:
    """``a.{b, c}`` -> ``a.b``, ``a.c``; other spans as they are."""
    m = re.fullmatch(r"([\w.]+)\.\{([\w, .]+)\}", span)
    if m:
        return [f"{m.group(1)}.{part.strip()}" for part in m.group(2).split(",")]
    return [span]


def _module_exists(dotted: str) -> bool:
    """``pipeline.a.b`` names a module, or an attribute of one (``pipeline.infra.paths.remove_tree``)."""
    parts = dotted.split(".")
    obj = importlib.import_module(parts[0])
    for i, part in enumerate(parts[1:], start=2):
        if hasattr(obj, part):
            obj = getattr(obj, part)
        elif hasattr(obj, "__path__") and importlib.util.find_spec(".".join(parts[:i])) is not None:
            obj = importlib.import_module(".".join(parts[:i]))
        else:
            return False
    return True


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(REPO)))
def test_every_named_path_module_and_key_exists(doc: Path) -> None:
    missing = []
    for span in _spans(doc):
        text = span.split("=")[0].split(" ")[0].rstrip(":,")
        for item in _expand(text):
            if re.fullmatch(r"(pipeline|tests|bench|configs|notebooks|docs|\.ci)/[\w./-]*", item):
                if not (REPO / item.split("::")[0]).exists() and "<" not in item and "*" not in item:
                    missing.append(item)
            elif re.fullmatch(r"pipeline(\.\w+)+", item):
                if not _module_exists(item.removesuffix(".py")):
                    missing.append(item)
            elif re.fullmatch(r"[\w/]+\.py", item):  # a file relative to pipeline/ or the doc (weights.md: the authors')
                if not any((d / item).exists() for d in (REPO / "pipeline", doc.parent)) and doc.name != "weights.md":
                    missing.append(item)
            elif re.fullmatch(r"[a-z0-9_]+(\.[a-z0-9_]+)+(\.\*)?", item) and item.split(".")[0] in SECTIONS:
                if item.rsplit(".", 1)[-1] in FILE_TYPES:
                    continue  # a file (``pairs.txt``), not a key
                key = item.removesuffix(".*")
                function = key.count(".") == 1 and _module_exists(f"pipeline.{key}")  # ``pairs.run``: a module's function
                if key not in KEYS and not any(k.startswith(key + ".") for k in KEYS) and not function:
                    missing.append(item)
    assert missing == [], f"{doc.relative_to(REPO)} names what does not exist: {sorted(set(missing))}"


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(REPO)))
def test_no_machine_paths(doc: Path) -> None:
    found = [m.group(0) for m in MACHINE_PATH.finditer(doc.read_text(encoding="utf-8"))]
    assert found == [], f"{doc.relative_to(REPO)}: machine paths {found}"


def test_the_readme_is_short_and_links_every_doc_and_command() -> None:
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    assert len(readme.splitlines()) <= 160
    for page in (REPO / "docs").glob("*.md"):
        assert f"docs/{page.name}" in readme, page.name
    for command in COMMANDS:
        assert f"`{command}`" in readme or f"pipeline {command}" in readme, command
    for link in re.findall(r"\]\(([^)#]+)", readme):  # relative links resolve
        if not link.startswith("http"):
            assert (REPO / link).exists(), link


def test_the_readme_test_command_is_what_ci_runs() -> None:
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    ci = (REPO / ".ci" / "run").read_text()
    assert "    python -m pytest -q\n" in readme and "\npython -m pytest -q\n" in ci


def test_the_configuration_page_lists_every_key_with_its_default() -> None:
    page = (REPO / "docs" / "configuration.md").read_text(encoding="utf-8")
    listed = dict(re.findall(r"^\| `([\w.]+)` \| `(.*)` \|$", page, flags=re.M))
    config = load_config(None, [])

    assert sorted(listed) == sorted(KEYS)
    for key in KEYS:
        node = config
        for part in key.split("."):
            node = node[part]
        assert json.loads(listed[key]) == node, key


def _options_of(command: str, capsys) -> set[str]:
    """The options a command's --help lists."""
    from pipeline.cli import main

    with pytest.raises(SystemExit):
        main([command, "--help"])
    return set(re.findall(r"(?<![\w-])(--[a-z][\w-]*)", capsys.readouterr().out))


def test_every_option_the_docs_give_a_command_is_one_of_its_options(capsys) -> None:
    options = {command: _options_of(command, capsys) for command in COMMANDS}
    wrong = []
    for doc in DOCS:
        lines = doc.read_text(encoding="utf-8").splitlines()
        for n, line in enumerate(lines):
            found = re.search(r"python -m pipeline (\w+)", line)
            if not found or found.group(1) not in COMMANDS:
                continue
            text = line[found.end():]
            while text.rstrip().endswith("\\") and n + 1 < len(lines):  # a command continued on the next line
                n += 1
                text += " " + lines[n]
            text = text.split("`")[0] if "`" in line[:found.start()] else text  # a span ends at its backtick
            for option in re.findall(r"(?<![\w-])(--[a-z][\w-]*)", text):
                if option not in options[found.group(1)]:
                    wrong.append(f"{doc.relative_to(REPO)}:{n + 1}: {found.group(1)} {option}")
    assert wrong == [], wrong
    every = set().union(*options.values())
    page = (REPO / "docs" / "commands.md").read_text(encoding="utf-8")
    named = set(re.findall(r"`(--[a-z][\w-]*)", page))
    assert named - every == set(), f"docs/commands.md names options no command has: {sorted(named - every)}"


def test_the_stage_signature_the_docs_give_is_the_stages_own() -> None:
    import inspect

    from pipeline.stages import TABLE

    real = {tuple(inspect.signature(s.load().run).parameters) for s in TABLE}
    assert real == {("conf", "inputs", "out")}
    claims = [(doc, m.group(1)) for doc in DOCS for m in re.finditer(r"`run\(([^`)]*)\)", doc.read_text(encoding="utf-8"))]
    assert claims, "the docs no longer say what a stage's function looks like"
    for doc, args in claims:
        names = tuple(a.split(":")[0].strip() for a in args.split(","))
        assert names == ("conf", "inputs", "out"), f"{doc.relative_to(REPO)}: run({args}) is not the stages' signature"
