"""Table FDDB (``tab:fddb``) and its figure from the cross-validation runs of :mod:`eval.fddb_table`.

Reads ``RESULTS/PROFILE/fddb/ROW/folds/fold-XX/metrics.json`` and ``cv_config.json`` (and
``RUNS/PROFILE/fddb/ROW/folds/fold-XX/predictions.json`` for the figure), writes
``RESULTS/PROFILE/fddb/table.md``, ``table.json`` and ``figure.png``:

* the paper's layout: one row per method and metric (AP^Theta_star, MR^Theta_star), columns
  F-1..F-10 and the average, each of our rows with the paper's row under it;
* the gain of R (feature-region refinement) per fold: Ellipse R-CNN- with R minus without R, in
  AP^Theta_star (higher is better) and MR^Theta_star (lower is better), against the paper's
  claim of +5.5 and -4.6 on average;
* a context table of the ellipse-IoU metrics (AP_star over IoU 0.75:0.95, AP@0.75, AP50:95);
* the budget, read from each row's ``cv_config.json``.

An average is given only over the folds every row has finished; a fold that some row lacks is
shown as "–".
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from quadric_slam.ellipse import ellipse_bbox
from quadric_slam.scene_io import atomic_write_json, atomic_write_text

from .fddb import N_FOLDS, TABLE_KEYS
from .fddb_table import FDDB_ROWS, PAPER_FDDB, data_dir, record_dir, row_dir
from .table_rows import row_by_key

CONTEXT_KEYS = ("AP_star", "AP@0.75", "AP50:95")
METRIC_NAMES = {"AP_theta_star": "AP<sup>Θ</sup><sub>★</sub>", "MR_theta_star": "MR<sup>Θ</sup><sub>★</sub>",
                "AP_star": "AP<sub>★</sub>", "AP@0.75": "AP<sub>75</sub>", "AP50:95": "AP<sub>50:95</sub>"}
#: The paper's claim for R on FDDB (Sec. V-C): AP^Theta_star +5.5, MR^Theta_star -4.6 on average.
PAPER_R_GAIN = {"AP_theta_star": 5.5, "MR_theta_star": -4.6}
GT_COLOR = (40, 220, 40)
PRED_COLORS = {"mask_rcnn_plus": (255, 140, 0), "ellipse_rcnn_minus": (230, 60, 230),
               "ellipse_rcnn_minus_r": (230, 30, 30)}


def _fmt(v) -> str:
    return "–" if v is None else f"{v:.1f}"


def read_fold_metrics(results: Path, profile: str, key: str) -> dict[int, dict]:
    """``{fold: metrics dict}`` of the finished folds of one row."""
    out = {}
    for f in range(1, N_FOLDS + 1):
        p = record_dir(results, profile, key) / "folds" / f"fold-{f:02d}" / "metrics.json"
        if p.is_file():
            out[f] = json.loads(p.read_text(encoding="utf-8"))
    return out


def row_values(per_fold: dict[int, dict], key: str, common: list[int]) -> dict:
    """``{"folds": {fold: value or None}, "avg": mean over ``common`` folds or None}`` of one metric."""
    folds = {f: (per_fold[f].get(key) if f in per_fold else None) for f in range(1, N_FOLDS + 1)}
    vals = [folds[f] for f in common if folds[f] is not None]
    return {"folds": folds, "avg": float(np.mean(vals)) if common and len(vals) == len(common) else None}


def budget_line(results: Path, profile: str, key: str) -> str | None:
    """One line of the row's training budget from its ``cv_config.json`` (None before any run)."""
    p = record_dir(results, profile, key) / "cv_config.json"
    if not p.is_file():
        return None
    c = json.loads(p.read_text(encoding="utf-8"))
    init = f"backbone and RPN from `{c['init_weights']}`" if c.get("init_weights") else "random init"
    return (f"{c['max_iters']} iterations of batch {c['batch_size']} per fold ({c['optimizer']}, lr {c['lr']:g}), "
            f"images {c['model']['image_size']} px (longer side), {init}, "
            f"rotations up to {c['max_rotation_deg']:g} deg")


def build_table(results: Path, profile: str) -> dict:
    """The table as a dict: ours and the paper's per row and metric, the gain of R, the budget."""
    per_row = {k: read_fold_metrics(results, profile, k) for k in FDDB_ROWS}
    common = [f for f in range(1, N_FOLDS + 1) if all(f in per_row[k] for k in FDDB_ROWS)]
    rows = {}
    for k in FDDB_ROWS:
        r = row_by_key(k)
        rows[k] = {"name": r.name, "R": None if r.marks is None else bool(r.marks[0]),
                   "ours": {m: row_values(per_row[k], m, common) for m in (*TABLE_KEYS, *CONTEXT_KEYS)},
                   "paper": {m: {"folds": dict(zip(range(1, N_FOLDS + 1), PAPER_FDDB[k][i][:N_FOLDS])),
                                 "avg": PAPER_FDDB[k][i][N_FOLDS]} for i, m in enumerate(TABLE_KEYS)},
                   "budget": budget_line(results, profile, k)}
    gain = {}
    for m in TABLE_KEYS:
        w, wo = rows["ellipse_rcnn_minus_r"]["ours"][m], rows["ellipse_rcnn_minus"]["ours"][m]
        folds = {f: (w["folds"][f] - wo["folds"][f] if w["folds"][f] is not None and wo["folds"][f] is not None
                     else None) for f in range(1, N_FOLDS + 1)}
        vals = [folds[f] for f in common]
        better = [(v > 0) if m.startswith("AP") else (v < 0) for v in vals if v is not None]
        gain[m] = {"folds": folds, "avg": float(np.mean(vals)) if vals else None,
                   "folds_better": int(sum(better)), "paper_avg": PAPER_R_GAIN[m]}
    return {"profile": profile, "folds_done": common, "rows": rows, "r_gain": gain}


def table_markdown(t: dict) -> str:
    """Table FDDB in the paper's layout, the gain of R, the context metrics and the budget."""
    folds = range(1, N_FOLDS + 1)
    head = "| Method | Metric | R | | " + " | ".join(f"F-{f}" for f in folds) + " | Avg. |"
    sep = "|---|---|:-:|---|" + "---:|" * (N_FOLDS + 1)
    lines = [f"# Table FDDB (tab:fddb): 10-fold cross-validation on FDDB faces, profile `{t['profile']}`", "",
             "Command: `python -m eval fddb-table all --profile " + t["profile"] + "` (see the README, Table FDDB).",
             "", f"Folds done by every row: {', '.join(map(str, t['folds_done'])) or 'none'}; the averages are "
             "over those folds.", "", head, sep]
    for m in TABLE_KEYS:
        for k, r in t["rows"].items():
            mark = "--" if r["R"] is None else ("✓" if r["R"] else "")
            ours, paper = r["ours"][m], r["paper"][m]
            lines.append(f"| {r['name']} | {METRIC_NAMES[m]} | {mark} | ours | "
                         + " | ".join(_fmt(ours["folds"][f]) for f in folds) + f" | {_fmt(ours['avg'])} |")
            lines.append("| | | | *paper* | " + " | ".join(f"*{_fmt(paper['folds'][f])}*" for f in folds)
                         + f" | *{_fmt(paper['avg'])}* |")
    lines += ["", "Percent. AP higher is better, MR lower is better. IoU 0.75 (ellipse IoU); ★: angle error "
              "10° down to 2° in steps of 2°. R: the ellipse regressed from the refined box (feature-region "
              "refinement) instead of the RPN proposal.", "",
              "## Does R help? Ellipse R-CNN- with R minus without R", "",
              "| | " + " | ".join(f"F-{f}" for f in folds) + " | Avg. | folds better | paper (avg.) |",
              "|---|" + "---:|" * (N_FOLDS + 3)]
    for m, g in t["r_gain"].items():
        sign = lambda v: "–" if v is None else f"{v:+.1f}"  # noqa: E731
        lines.append(f"| {METRIC_NAMES[m]} | " + " | ".join(sign(g["folds"][f]) for f in folds)
                     + f" | {sign(g['avg'])} | {g['folds_better']} of {len(t['folds_done'])} | {g['paper_avg']:+.1f} |")
    lines += ["", "## Ellipse-IoU metrics (context; no angle criterion), averages", "",
              "| Method | R | " + " | ".join(METRIC_NAMES[m] for m in CONTEXT_KEYS) + " |",
              "|---|:-:|" + "---:|" * len(CONTEXT_KEYS)]
    for k, r in t["rows"].items():
        mark = "--" if r["R"] is None else ("✓" if r["R"] else "")
        lines.append(f"| {r['name']} | {mark} | " + " | ".join(_fmt(r["ours"][m]["avg"]) for m in CONTEXT_KEYS) + " |")
    lines += ["", "AP<sub>★</sub>: ellipse IoU 0.75:0.05:0.95; AP<sub>50:95</sub>: ellipse IoU 0.50:0.05:0.95 "
              "(the paper's Table fddbStandard uses the pixel IoU of the masks instead).", "", "## Budget", ""]
    for k, r in t["rows"].items():
        lines.append(f"- **{r['name']}{' with R' if r['R'] else ' without R' if r['R'] is False else ''}**: "
                     f"{r['budget'] or 'not trained'}")
    lines += ["", "Figure (`figure.png`): one column per photo of the first finished fold (faces cut by the image "
              "border first), one row per method; ground truth green, predictions at score >= 0.5 orange "
              "(Mask R-CNN+), magenta (without R) and red (with R).", "",
              "The paper trains each fold for 30,000 iterations from MS COCO weights on a GPU; the `cpu` "
              "profile is a small fraction of that, so compare the ordering of the rows, not the values."]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- figure


def _cut_by_border(ellipse, width: int, height: int) -> bool:
    """Whether the ellipse ``(cx, cy, a, b, theta)`` reaches outside the image (its box, Eq. 4, leaves it)."""
    x0, y0, x1, y1 = ellipse_bbox(np.asarray(ellipse, float))
    return bool(x0 < -0.5 or y0 < -0.5 or x1 > width - 0.5 or y1 > height - 0.5)


def pick_figure_images(fold_set, n: int) -> list:
    """``n`` images (:class:`detector.coco_format.CocoImage`) of a fold's
    :class:`~detector.coco_format.EllipseCocoSet`: those with a face cut by the border first (the
    paper's extreme cases), then images with several faces; in file order within each group."""
    anns = {k: [a.ellipse for a in v] for k, v in fold_set.by_image().items() if v}
    images = [im for im in fold_set.images if im.id in anns]
    cut = [im for im in images if any(_cut_by_border(e, im.width, im.height) for e in anns[im.id])]
    several = [im for im in images if im not in cut and len(anns[im.id]) >= 2]
    rest = [im for im in images if im not in cut and im not in several]
    k = max(1, n // 2)
    return (cut[:k] + several[:n] + rest[:n])[:n]


def _tile(rgb: np.ndarray, gts: list, preds: list, color, title: str, scale: int = 2) -> np.ndarray:
    from .contact_sheet import draw_ellipse

    canvas = cv2.resize(rgb, None, fx=scale, fy=scale, interpolation=cv2.INTER_LINEAR)
    pad = np.full((2 * 256 - canvas.shape[0], canvas.shape[1], 3), 255, np.uint8) if canvas.shape[0] < 512 else None
    for e in gts:
        draw_ellipse(canvas, e, scale, GT_COLOR, 2)
    for e in preds:
        draw_ellipse(canvas, e, scale, color, 2)
    if pad is not None:
        canvas = np.concatenate([canvas, pad], axis=0)
    if canvas.shape[1] < 512:
        canvas = np.concatenate([canvas, np.full((canvas.shape[0], 512 - canvas.shape[1], 3), 255, np.uint8)], axis=1)
    strip = np.full((24, canvas.shape[1], 3), 255, np.uint8)
    cv2.putText(strip, title, (6, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([strip, canvas], axis=0)


def fddb_figure(runs: Path, profile: str, fold: int, n: int = 4, score_thresh: float = 0.5) -> np.ndarray | None:
    """Grid: one column per image of ``fold`` (faces cut by the border first), one row per method;
    GT ellipses green, predictions at ``score >= score_thresh`` in the row's colour. None when a
    row has no predictions for the fold."""
    from detector.coco_format import read_ellipse_coco_set
    from detector.image_io import read_image_rgb

    from .contact_sheet import tile_grid

    ddir = data_dir(runs, profile)
    fold_set = read_ellipse_coco_set(ddir / f"fold-{fold:02d}.json", need_images=True, require_ellipse=True)
    chosen = pick_figure_images(fold_set, n)
    gts = {k: [a.ellipse for a in v] for k, v in fold_set.by_image().items()}
    tiles = []
    for k in FDDB_ROWS:
        p = row_dir(runs, profile, k) / "folds" / f"fold-{fold:02d}" / "predictions.json"
        if not p.is_file():
            return None
        preds: dict[int, list] = {}
        for r in json.loads(p.read_text(encoding="utf-8")):
            if r["score"] >= score_thresh:
                preds.setdefault(r["image_id"], []).append(r["ellipse"])
        marks = row_by_key(k).marks
        label = row_by_key(k).name + ("" if marks is None else " with R" if marks[0] else " without R")
        for im in chosen:
            rgb = read_image_rgb(ddir / im.file_name)
            found, gt = preds.get(im.id, []), gts.get(im.id, [])
            tiles.append(_tile(rgb, gt, found, PRED_COLORS[k], f"{label}: {len(found)} found, {len(gt)} GT"))
    return tile_grid(tiles, cols=len(chosen))


def render_table(runs: Path, results: Path, profile: str, figure_fold: int | None = None) -> Path:
    """Write ``RESULTS/PROFILE/fddb/table.md|json`` and ``figure.png``; returns the table's path."""
    from .coco_io import write_png_atomic

    out = Path(results) / profile / "fddb"
    t = build_table(Path(results), profile)
    atomic_write_json(out / "table.json", t)
    md = out / "table.md"
    atomic_write_text(md, table_markdown(t))
    fold = figure_fold or (t["folds_done"][0] if t["folds_done"] else None)
    if fold is not None:
        grid = fddb_figure(Path(runs), profile, fold)
        if grid is not None:
            write_png_atomic(out / "figure.png", grid)
    return md
