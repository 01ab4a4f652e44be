"""A model as one self-contained HTML page: its points and camera frusta on a canvas, turned by dragging
and zoomed with the wheel. No library, no network: the geometry is embedded as JSON and drawn by a few
lines of plain JavaScript, so the file opens offline and can be sent as it is."""

from __future__ import annotations

import html
import json
from pathlib import Path

import numpy as np
import pycolmap

from pipeline.io.atomic import write_text_atomic
from pipeline.outputs.visualize import model_geometry

_PAGE = """<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>{title}</title>
<style>body{{margin:0;background:#111;color:#ddd;font:13px sans-serif}}#info{{position:absolute;left:8px;top:6px}}
canvas{{display:block;width:100vw;height:100vh;cursor:grab}}</style></head>
<body><div id="info">{title}: {cameras} cameras, {points} points{drawn}. Drag to turn, wheel to zoom, shift-drag to move.</div>
<canvas id="view"></canvas>
<script id="model" type="application/json">{data}</script>
<script>
"use strict";
const M = JSON.parse(document.getElementById("model").textContent);
const cv = document.getElementById("view"), g = cv.getContext("2d");
let yaw = -0.9, pitch = 0.5, zoom = 1, panX = 0, panY = 0;
const all = M.points.concat(M.centres);
const mid = [0, 1, 2].map(k => all.length ? all.reduce((s, p) => s + p[k], 0) / all.length : 0);
const radius = Math.max(1e-9, ...all.map(p => Math.hypot(p[0] - mid[0], p[1] - mid[1], p[2] - mid[2])));
function project(p) {{
  const x = p[0] - mid[0], y = p[1] - mid[1], z = p[2] - mid[2];
  const cy = Math.cos(yaw), sy = Math.sin(yaw), cp = Math.cos(pitch), sp = Math.sin(pitch);
  const u = cy * x - sy * y, v = sy * x + cy * y;
  const s = zoom * 0.45 * Math.min(cv.width, cv.height) / radius;
  return [cv.width / 2 + panX + s * u, cv.height / 2 + panY - s * (cp * z - sp * v), cp * v + sp * z];
}}
function draw() {{
  cv.width = cv.clientWidth * devicePixelRatio; cv.height = cv.clientHeight * devicePixelRatio;
  g.fillStyle = "#111"; g.fillRect(0, 0, cv.width, cv.height);
  const order = M.points.map((p, i) => [project(p), i]).sort((a, b) => b[0][2] - a[0][2]);
  const size = Math.max(1, devicePixelRatio * 1.5);
  for (const [q, i] of order) {{
    const c = M.colors[i];
    g.fillStyle = "rgb(" + (255 * c[0] | 0) + "," + (255 * c[1] | 0) + "," + (255 * c[2] | 0) + ")";
    g.fillRect(q[0] - size / 2, q[1] - size / 2, size, size);
  }}
  g.strokeStyle = "#e33"; g.lineWidth = devicePixelRatio;
  M.centres.forEach((c, i) => {{
    const o = project(c), q = M.corners[i].map(project);
    g.beginPath();
    for (const k of [0, 1, 2, 3]) {{ g.moveTo(o[0], o[1]); g.lineTo(q[k][0], q[k][1]); }}
    g.moveTo(q[3][0], q[3][1]); for (const k of [0, 1, 2, 3]) g.lineTo(q[k][0], q[k][1]);
    g.stroke();
  }});
}}
let drag = null;
cv.addEventListener("pointerdown", e => {{ drag = [e.clientX, e.clientY, e.shiftKey]; cv.setPointerCapture(e.pointerId); }});
cv.addEventListener("pointerup", () => {{ drag = null; }});
cv.addEventListener("pointermove", e => {{
  if (!drag) return;
  const dx = e.clientX - drag[0], dy = e.clientY - drag[1];
  if (drag[2]) {{ panX += dx * devicePixelRatio; panY += dy * devicePixelRatio; }}
  else {{ yaw += dx * 0.01; pitch = Math.max(-1.55, Math.min(1.55, pitch + dy * 0.01)); }}
  drag = [e.clientX, e.clientY, drag[2]]; draw();
}});
cv.addEventListener("wheel", e => {{ e.preventDefault(); zoom *= Math.exp(-e.deltaY * 0.001); draw(); }}, {{passive: false}});
addEventListener("resize", draw);
draw();
</script></body></html>
"""


def viewer_data(rec: pycolmap.Reconstruction, max_points: int = 30000,
                geometry: dict[str, np.ndarray] | None = None) -> dict[str, list]:
    """The geometry the page embeds (``geometry``: :func:`~pipeline.outputs.visualize.model_geometry` of ``rec`` when the
    caller has it already), rounded to 1e-4 of the scene's size, colours to 3 decimals."""
    g = geometry if geometry is not None else model_geometry(rec, max_points=max_points)
    span = np.concatenate([g["points"], g["centres"]]) if len(g["centres"]) else g["points"]
    step = 1e-4 * (float(np.ptp(span, axis=0).max()) if len(span) > 1 else 1.0) or 1e-4
    decimals = max(0, int(-np.floor(np.log10(step))))

    def rounded(a: np.ndarray) -> list:
        return np.round(a.astype(np.float64), decimals).tolist()

    return {"points": rounded(g["points"]), "colors": np.round(g["colors"], 3).tolist(),
            "centres": rounded(g["centres"]), "corners": rounded(g["corners"]), "names": g["names"].tolist()}


def write_viewer(rec: pycolmap.Reconstruction, path: str | Path, title: str,
                 geometry: dict[str, np.ndarray] | None = None) -> Path:
    """Write the page for ``rec`` to ``path`` (atomically) and return the path."""
    data = viewer_data(rec, geometry=geometry)
    text = json.dumps(data, separators=(",", ":")).replace("</", "<\\/")  # the JSON cannot close its script tag
    total, shown = rec.num_points3D(), len(data["points"])
    drawn = "" if shown == total else f" ({shown:,} drawn: the far 2% and, beyond 30,000, a sample left out)"
    page = _PAGE.format(title=html.escape(title), cameras=len(data["centres"]), points=f"{total:,}", drawn=drawn,
                        data=text)
    write_text_atomic(Path(path), page)
    return Path(path)
