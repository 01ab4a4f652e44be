"""The mapping stage: the scene's COLMAP database mapped into ``mapped/<k>/`` (:mod:`pipeline.sfm.mapper`:
incremental mapping, ``mapping.attempts`` seeds, model merging, the relaxed pass, final bundle adjustment,
principal points), with the cameras the database stage grouped. A mapping that reached its time limit keeps
the models it has and is incomplete: the next run maps the scene again."""

from __future__ import annotations

import logging
from pathlib import Path

from pipeline.io.digest import file_sha1
from pipeline.sfm.mapper import run_with_info
from pipeline.stages import StageInputs
from pipeline.stages.cache import done_info, note

logger = logging.getLogger(__name__)


def key_parts(conf: dict, inputs: StageInputs) -> object:
    """The mapping settings, and, when a model is grown (``mapping.grow_from``), that model's content."""
    grow = conf["mapping"].get("grow_from")
    if not grow:
        return conf
    files = sorted(p for p in Path(grow).glob("*.bin") if p.is_file())
    return conf, {p.name: file_sha1(p) for p in files}


def run(conf: dict, inputs: StageInputs, out: Path) -> Path:
    """Map the scene's database into ``out`` (none of its pairs verified: no model)."""
    if not int(done_info(inputs["verification"]).get("verified", 0)):
        out.mkdir()
        note(out, models={})
        return out
    soft, hard = inputs.context.mapping_limits()
    fixed = bool(conf["cameras"]["file"]) and conf["cameras"]["known"] == "fixed"
    models, mapped = run_with_info(conf["mapping"], int(conf["run"]["seed"]), inputs["database"], inputs.scene().image_dir,
                                   out, hard, soft=soft, fixed_intrinsics=fixed,
                                   parts_executor=inputs.context.parts_executor())
    note(out, models={k: m.num_reg_images() for k, m in models.items()}, mapper_models=mapped.get("mapper_models", []),
         time_limited=mapped["time_limited"], **{k: mapped[k] for k in ("parts", "nodes", "grew") if k in mapped},
         **({"complete": False} if mapped["time_limited"] else {}))
    return out
