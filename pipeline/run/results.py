"""What a run did, for people and for ``summary.json``: per-scene results, the run summary and its report."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from pipeline.sfm.geometry import Pose
from pipeline.stages import STAGES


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
    partial: bool = False  # a stage could not do all its work (time ran out, pairs failed): a rerun does the rest
    poses: dict[str, Pose] = field(default_factory=dict, repr=False)

    @classmethod
    def failed(cls, key: str, images: int, problems: list[str], exc: BaseException) -> SceneResult:
        """The result of a scene whose run raised ``exc``."""
        return cls(key, images=images, problems=list(problems), error=f"{type(exc).__name__}: {exc}")

    TABLE_HEAD = ("| scene | images | pairs | matched | verified | registered | time | notes |\n"
                  "|---|---:|---:|---:|---:|---:|---:|---|")

    @property
    def finished(self) -> bool:
        """Whether the scene ran to the end (its last stage done): its rows are then this run's."""
        return STAGES[-1] in self.status and self.error is None

    def one_line(self) -> str:
        """The log line of a finished scene: registered images, stage times, the model folder."""
        times = ", ".join(f"{k} {v:.1f}s" for k, v in self.times.items())
        model = f"; model {self.model_dir}" if self.model_dir else ""
        return f"{self.registered}/{self.images} registered; time per stage: {times}{model}"

    def table_row(self) -> str:
        """The scene's row of the summary table (the time of each stage is in the log line and summary.json)."""
        note = self.error or ("; ".join(self.problems[:2]) if self.problems else "")
        return (f"| {self.key} | {self.images} | {self.pairs} | {self.pairs_matched} | {self.pairs_verified} | "
                f"{self.registered}/{self.images} | {sum(self.times.values()):.1f}s | {note} |")

    def degraded(self) -> str | None:
        """Why this scene's rows are not a reconstruction of it (None when they are)."""
        if self.error:
            return f"{self.key}: failed ({self.error})"
        if STAGES[-1] not in self.status:
            why = "; ".join(self.problems[:2]) or "stopped before mapping"
            return f"{self.key}: not reconstructed ({why})"
        left = ", ".join(k for k, v in self.status.items() if v == "incomplete")
        unfinished = f"{left} did not finish (time ran out or pairs failed); rerun the same command to do the rest"
        if self.best_model is None:
            return f"{self.key}: no model could be reconstructed" + (f": {unfinished}" if self.partial else "")
        if self.partial:
            return f"{self.key}: {self.registered}/{self.images} registered, but {unfinished}"
        return None

    def to_json(self) -> dict:
        """A JSON-serialisable summary (without the poses)."""
        d = asdict(self)
        d.pop("poses")
        return d


@dataclass
class RunSummary:
    """Everything a run did: the layout found, the matcher used (and any fallback), each unit's result
    (a :class:`SceneResult`, or an IMC2025 dataset's), the time budget's decisions and the scores."""

    kind: str  # imc2023 | imc2024 | folder | imc2025
    layout: str
    matcher: str
    matcher_fallback: str | None
    submission: str
    units: list
    total_time: float = 0.0
    split: str | None = None
    budget: list = field(default_factory=list)  # pipeline.run.budget.Decision per unit, when a budget was given
    scores: dict | None = None  # metric -> the result of pipeline.metrics.evaluate.evaluate, where labels were found
    models: dict = field(default_factory=dict)  # with --model-out: scene key -> pipeline.outputs.model_out.ModelStats per model

    @property
    def scenes(self) -> list:
        """The units' results (scenes; IMC2025: datasets)."""
        return self.units

    def degraded(self) -> list[str]:
        """One line per unit whose rows are not this run's result: it failed, was not finished, or produced
        no model (its images get earlier or fallback poses)."""
        return [line for u in self.units if (line := u.degraded())]

    def to_json(self) -> dict:
        """A JSON-serialisable form for ``summary.json``."""
        return {
            "kind": self.kind,
            "layout": self.layout,
            "split": self.split,
            "matcher": self.matcher,
            "matcher_fallback": self.matcher_fallback,
            "submission": self.submission,
            "total_time": round(self.total_time, 3),
            "scenes" if self.kind != "imc2025" else "datasets": [u.to_json() for u in self.units],
            "budget": [d.describe() for d in self.budget],
            "scores": {m: {k: r[k] for k in ("mean", "datasets", "scenes") if k in r} for m, r in (self.scores or {}).items()},
        }

    def table(self) -> str:
        """The per-unit summary as a Markdown table."""
        if not self.units:
            return "(no scenes)"
        return "\n".join([type(self.units[0]).TABLE_HEAD, *(u.table_row() for u in self.units)])

    def scores_table(self) -> str:
        """The scores against the labels as a Markdown table ("" when the run was not scored)."""
        if not self.scores:
            return ""
        if "imc2025" in self.scores:
            r = self.scores["imc2025"]
            lines = ["| dataset | IMC2025 score | mAA | clusterness |", "|---|---:|---:|---:|"]
            lines += [f"| {d} | {r['datasets'][d]:.4f} | {r['maa'][d]:.4f} | {r['clusterness'][d]:.4f} |"
                      for d in (u.key for u in self.units) if d in r["datasets"]]
            return "\n".join(lines)
        metrics = sorted(self.scores)
        lines = ["| scene | " + " | ".join(f"mAA {m}" for m in metrics) + " |", "|---|" + "---:|" * len(metrics)]
        for key in (u.key for u in self.units):
            if all(key in self.scores[m]["scenes"] for m in metrics):
                lines.append(f"| {key} | " + " | ".join(f"{self.scores[m]['scenes'][key]:.4f}" for m in metrics) + " |")
        return "\n".join(lines)

    def report(self) -> str:
        """What the command prints: the table, the matcher fallback, the budget's decisions, the scores."""
        parts = [self.table()]
        if self.matcher_fallback:
            parts.append(f"NOTE: {self.matcher_fallback}")
        if self.budget:
            parts.append("time budget:\n" + "\n".join(f"  {d.describe()}" for d in self.budget))
        if self.scores_table():
            parts.append(self.scores_table())
        parts.append(f"submission: {self.submission} ({self.total_time:.1f}s)")
        return "\n\n".join(parts)
