"""The answer a grower or robot engineer reads: one row per localized fruit (``fruit.csv``), a summary
paragraph and table (``report.md``) and a plot of the sizes (``fruit_sizes.png``).

Columns of ``fruit.csv`` (world frame of the poses; metres unless the name says otherwise):

* ``id``: the object id of ``ellipsoids.json``;
* ``x_m, y_m, z_m``: the ellipsoid's centre;
* ``diameter0_mm, diameter1_mm, diameter2_mm``: twice the radii, in the ellipsoid's axis order
  (``ellipsoids.json`` ``radii``), and ``axis{i}_{x,y,z}``: the unit direction of axis ``i`` (the
  columns of ``rotation``), so diameter ``i`` is measured along ``axis i``;
* ``volume_cm3``: ``4/3 pi r0 r1 r2``;
* ``sigma_position_mm``: 1-sigma of the centre, the square root of the largest eigenvalue of the
  3x3 position block of the covariance (the worst direction); ``sigma_size_percent``: 1-sigma of the
  size, the root mean square of the log-radii standard deviations, as a percentage. The covariance
  (``ellipsoids.json``) is 9x9 over position, rotation (tangent space, rad) and log-radii, in the
  world frame. Empty when no covariance was computed;
* ``views``: the number of images the fruit was seen in; ``mean_score``: the mean detector score of
  its detections (empty for detections without a score); ``reprojection_rms_px``;
* with ``--gt`` also ``gt_id, position_error_cm, size_error_percent, rotation_error_deg``.
"""
from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from quadric_slam.scene_io import Detection, atomic_write_bytes

BASE_COLUMNS = (["id", "x_m", "y_m", "z_m", "diameter0_mm", "diameter1_mm", "diameter2_mm", "volume_cm3",
                 "sigma_position_mm", "sigma_size_percent", "views", "mean_score", "reprojection_rms_px"]
                + [f"axis{i}_{c}" for i in range(3) for c in "xyz"])
GT_COLUMNS = ["gt_id", "position_error_cm", "size_error_percent", "rotation_error_deg"]


def _sigmas(cov: np.ndarray | None) -> tuple[float | None, float | None]:
    """(1-sigma position in m, 1-sigma relative size) from the 9x9 covariance, or Nones."""
    if cov is None:
        return None, None
    c = np.asarray(cov, float)
    pos = float(np.sqrt(max(np.linalg.eigvalsh(0.5 * (c[:3, :3] + c[:3, :3].T)).max(), 0.0)))
    size = float(np.sqrt(np.clip(np.diag(c)[6:9], 0, None).mean()))
    return pos, size


def fruit_rows(objects: Sequence, detections: Mapping[str, Sequence[Detection]],
               report: dict | None = None) -> list[dict]:
    """One dict per localized object (``fusion.pipeline.LocalizedObject``), keys :data:`BASE_COLUMNS`
    (+ :data:`GT_COLUMNS` when ``report`` from :func:`fusion.report.build_report` is given)."""
    by_id = {r["id"]: r for r in report["objects"]} if report else {}
    rows = []
    for o in objects:
        e = o.ellipsoid
        r = np.asarray(e.radii, float)
        pos_sigma, size_sigma = _sigmas(o.covariance)
        scores = [detections[n][k].score for n, k in o.detections if detections[n][k].score is not None]
        row = {"id": int(o.id), "x_m": float(e.center[0]), "y_m": float(e.center[1]), "z_m": float(e.center[2]),
               **{f"diameter{i}_mm": 2000.0 * float(r[i]) for i in range(3)},
               "volume_cm3": 4.0 / 3.0 * math.pi * float(np.prod(r)) * 1e6,
               "sigma_position_mm": None if pos_sigma is None else 1000.0 * pos_sigma,
               "sigma_size_percent": None if size_sigma is None else 100.0 * size_sigma,
               "views": len(o.views), "mean_score": float(np.mean(scores)) if scores else None,
               "reprojection_rms_px": float(o.reprojection_rms_px)}
        rot = np.asarray(e.rotation, float)
        row.update({f"axis{i}_{c}": float(rot[j, i]) for i in range(3) for j, c in enumerate("xyz")})
        if report is not None:
            m = by_id.get(int(o.id))
            row.update({"gt_id": None if m is None else m["gt_id"],
                        "position_error_cm": None if m is None else m["position_error_cm"],
                        "size_error_percent": None if m is None else m["size_error_percent"],
                        "rotation_error_deg": None if m is None else m["rotation_error_deg"]})
        rows.append(row)
    return rows


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def fruit_csv(rows: list[dict], with_gt: bool) -> str:
    """The CSV text (header + one line per fruit; empty cells for unknown values)."""
    cols = BASE_COLUMNS + (GT_COLUMNS if with_gt else [])
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in rows:
        w.writerow([_cell(r.get(c)) for c in cols])
    return buf.getvalue()


def _detections_gave(n: int) -> str:
    return f"{n} detection{'' if n == 1 else 's'} gave"


def summary_markdown(rows: list[dict], n_unlocalized: int, units_note: str = "") -> str:
    """The summary paragraph and the per-fruit table of ``report.md``."""
    lines = ["# Fruit found", ""]
    if not rows:
        lines += [f"No fruit was localized ({_detections_gave(n_unlocalized)} no object; see `ellipsoids.json` "
                  "`unlocalized` for why).", ""]
        return "\n".join(lines)
    d = np.array([np.mean([r[f"diameter{i}_mm"] for i in range(3)]) for r in rows])
    vol = np.array([r["volume_cm3"] for r in rows])
    sig = [r["sigma_position_mm"] for r in rows if r["sigma_position_mm"] is not None]
    para = (f"{len(rows)} fruit localized. Mean diameter: median {np.median(d):.0f} mm "
            f"(range {d.min():.0f}-{d.max():.0f} mm, "
            f"interquartile {np.percentile(d, 25):.0f}-{np.percentile(d, 75):.0f} mm); "
            f"total volume {vol.sum():.0f} cm^3.")
    if sig:
        worst = max(rows, key=lambda r: r["sigma_position_mm"] or 0.0)
        para += (f" Position 1-sigma: median {np.median(sig):.1f} mm; the least certain is fruit {worst['id']} "
                 f"({worst['sigma_position_mm']:.1f} mm, {worst['views']} views).")
    if n_unlocalized:
        para += f" {_detections_gave(n_unlocalized)} no object (`ellipsoids.json`, `unlocalized`)."
    if units_note:
        para += " " + units_note
    lines += [para, "", "![fruit sizes](fruit_sizes.png)", "",
              "| id | centre x, y, z (m) | diameters (mm) | volume (cm^3) | 1-sigma position (mm) | 1-sigma size (%) "
              "| views | mean score |",
              "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        sp = "" if r["sigma_position_mm"] is None else f"{r['sigma_position_mm']:.1f}"
        ss = "" if r["sigma_size_percent"] is None else f"{r['sigma_size_percent']:.1f}"
        ms = "" if r["mean_score"] is None else f"{r['mean_score']:.2f}"
        lines.append(f"| {r['id']} | {r['x_m']:.3f}, {r['y_m']:.3f}, {r['z_m']:.3f} | "
                     f"{r['diameter0_mm']:.0f} x {r['diameter1_mm']:.0f} x {r['diameter2_mm']:.0f} | "
                     f"{r['volume_cm3']:.0f} | "
                     f"{sp} | {ss} | {r['views']} | {ms} |")
    lines += ["", "Columns and conventions: `fruit.csv` (documented in the README, section *Results files*).", ""]
    return "\n".join(lines)


def sizes_plot_png(rows: list[dict]) -> bytes:
    """A histogram of the fruit's mean diameters (mm) as PNG bytes."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure  # not pyplot: no global state, and a shorter import

    d = [np.mean([r[f"diameter{i}_mm"] for i in range(3)]) for r in rows]
    fig = Figure(figsize=(5, 3), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    if d:
        ax.hist(d, bins=min(20, max(5, len(d) // 2)), color="#c8553d", edgecolor="white")
    ax.set_xlabel("mean diameter (mm)")
    ax.set_ylabel("fruit")
    ax.set_title(f"{len(d)} fruit")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def write_plot(path: Path, rows: list[dict]) -> None:
    atomic_write_bytes(path, sizes_plot_png(rows))
