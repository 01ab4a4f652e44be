"""The run's matcher: built once from the config, rebuilt only when its settings change, with the
documented fallback to SIFT when the TopicFM weights file a config names is missing (one the user asked for
on the command line is an error instead: exit 2)."""

from __future__ import annotations

import logging
from pathlib import Path

from pipeline.config import ConfigError, asked_keys
from pipeline.infra.failures import InputError
from pipeline.io.digest import stage_key
from pipeline.matchers import load_matcher
from pipeline.matchers.base import Matcher
from pipeline.matchers.refine import refined

logger = logging.getLogger(__name__)


def topicfm_source(topicfm_conf: dict) -> str | None:
    """Where a TopicFM model for the ``matcher.topicfm`` settings comes from: ``"weights"`` (the file
    exists), ``"random"`` (no weights path and ``random_init``) or None (a path that does not exist:
    the SIFT fallback; ``random_init`` never stands in for weights the config names)."""
    weights = topicfm_conf["weights"]
    if weights:
        return "weights" if Path(str(weights)).exists() else None  # a folder is refused by the loader, by name
    return "random" if topicfm_conf["random_init"] else None


class WeightsError(InputError):
    """A TopicFM weights file that exists but cannot be used; the message names the file and the problem."""


class MatcherProvider:
    """Builds the configured matcher on first use (and again only when the matcher settings change),
    falling back to SIFT with one loud warning when TopicFM weights are missing."""

    def __init__(self, config: dict) -> None:
        self.config = config
        self._matcher: Matcher | None = None
        self._key: str | None = None
        self.fallback: str | None = None

    @property
    def name(self) -> str:
        """Name of the matcher in use (the configured one before the first ``get``)."""
        return self._matcher.name if self._matcher is not None else self.config["matcher"]["name"]

    def get(self, config: dict | None = None) -> Matcher:
        """The matcher for ``config`` (default: the run's config)."""
        conf = (config or self.config)["matcher"]
        key = stage_key(conf["name"], conf[conf["name"]], conf["sift"], conf["second_size"], conf["crops"])  # what it reads
        if self._matcher is None or key != self._key:
            base = self._build(conf)
            self._matcher = base if base.name == "hloc" else refined(base, conf["second_size"], conf["crops"])
            self._key = key
        return self._matcher

    def _build(self, conf: dict) -> Matcher:
        if conf["name"] != "topicfm":
            return load_matcher(conf["name"], **conf[conf["name"]])
        tconf = dict(conf["topicfm"])
        weights = tconf["weights"]
        source = topicfm_source(tconf)
        if source == "weights":
            try:
                return load_matcher("topicfm", **tconf)  # resolves device "auto" itself
            except ConfigError:  # a device or precision this hardware cannot run: said as it is
                raise
            except (ValueError, OSError) as exc:  # unreadable or mismatched checkpoint: never silently SIFT
                message = str(exc) if str(weights) in str(exc) else f"{weights}: {exc}"
                raise WeightsError(f"cannot use the TopicFM weights (matcher.topicfm.weights): {message}") from None
        if source == "random":
            return load_matcher("topicfm", **tconf)  # benchmarks: published widths, random weights
        asked = asked_keys(self.config) & {"matcher.name", "matcher.topicfm.weights"}
        if asked:  # the user asked for TopicFM, or named its file, on the command line: never SIFT instead
            how = " and ".join(f"--set {k}" if k.endswith("weights") else "--matcher topicfm" for k in sorted(asked))
            raise WeightsError(f"TopicFM weights not found at '{weights}' (matcher.topicfm.weights), asked for with "
                               f"{how}: put topicfm_fast.ckpt / topicfm_plus.ckpt there or name the file with "
                               "--set matcher.topicfm.weights=PATH")
        message = (f"TopicFM weights not found at '{weights}' (config key matcher.topicfm.weights): "
                   "falling back to SIFT")
        if self.fallback != message:
            self.fallback = message
            logger.warning("!" * 80)
            logger.warning("!!! %s", message)
            logger.warning("!!! put topicfm_fast.ckpt / topicfm_plus.ckpt there or pass --set matcher.topicfm.weights=PATH")
            logger.warning("!" * 80)
        return load_matcher("sift", **conf["sift"])
