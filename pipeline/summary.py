"""What a run did, for people and for ``summary.json``: per-scene results and the run summary table."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from pipeline.geometry import Pose

STAGES = ("images", "pairs", "orientation", "matches", "keypoints", "verification", "database", "mapping")


@dataclass
class SceneResult:
    """What happened to one scene: counts, per-stage time and status, registered poses, problems."""

    key: str
    images: int = 0
    valid_images: int = 0
    pairs: int = 0
    pairs_matched: int = 0
    pairs_verified: int = 0
    registered: int = 0
    models: int = 0
    best_model: int | None = None
    model_dir: str | None = None  # the COLMAP model of the result: WORK/<dataset>/<scene>/sparse/<best>
    times: dict[str, float] = field(default_factory=dict)
    status: dict[str, str] = field(default_factory=dict)
    files: dict[str, str] = field(default_factory=dict)  # each stage's output, as this run used it
    problems: list[str] = field(default_factory=list)
    error: str | None = None
    kept_previous: int = 0  # registered rows kept from the earlier submission (scene not finished)
    poses: dict[str, Pose] = field(default_factory=dict, repr=False)

    @classmethod
    def failed(cls, key: str, images: int, problems: list[str], exc: BaseException) -> SceneResult:
        """The result of a scene whose run raised ``exc``."""
        return cls(key, images=images, problems=list(problems), error=f"{type(exc).__name__}: {exc}")

    def degraded(self) -> str | None:
        """Why this scene's rows are not a reconstruction of it (None when they are)."""
        if self.error:
            return f"{self.key}: failed ({self.error})"
        if "mapping" not in self.status:
            why = "; ".join(self.problems[:2]) or "stopped before mapping"
            return f"{self.key}: not reconstructed ({why})"
        if self.best_model is None:
            return f"{self.key}: no model could be reconstructed"
        return None

    def to_json(self) -> dict:
        """A JSON-serialisable summary (without the poses)."""
        d = asdict(self)
        d.pop("poses")
        return d


@dataclass
class RunSummary:
    """Everything a run did: the layout found, the matcher used (and any fallback), per-scene results."""

    layout: str
    matcher: str
    matcher_fallback: str | None
    submission: str
    scenes: list[SceneResult]
    total_time: float = 0.0
    split: str | None = None

    def degraded(self) -> list[str]:
        """One line per scene whose rows are not this run's reconstruction: it failed, was not finished,
        or produced no model (its images get earlier or fallback poses)."""
        return [line for s in self.scenes if (line := s.degraded())]

    def to_json(self) -> dict:
        """A JSON-serialisable form for ``summary.json``."""
        return {
            "layout": self.layout,
            "split": self.split,
            "matcher": self.matcher,
            "matcher_fallback": self.matcher_fallback,
            "submission": self.submission,
            "total_time": round(self.total_time, 3),
            "scenes": [s.to_json() for s in self.scenes],
        }

    def table(self) -> str:
        """The per-scene summary as a Markdown table."""
        head = "| scene | images | pairs | matched | verified | registered | " + " | ".join(STAGES) + " | notes |"
        sep = "|" + "---|" * (7 + len(STAGES))
        lines = [head, sep]
        for s in self.scenes:
            times = " | ".join(f"{s.times[k]:.1f}s" if k in s.times else "-" for k in STAGES)
            note = s.error or ("; ".join(s.problems[:2]) if s.problems else "")
            lines.append(
                f"| {s.key} | {s.images} | {s.pairs} | {s.pairs_matched} | {s.pairs_verified} | "
                f"{s.registered}/{s.images} | {times} | {note} |"
            )
        return "\n".join(lines)
