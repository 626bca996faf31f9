"""The paper's 2D tables from the evaluated rows (``python -m eval tables render``).

Reads ``RESULTS/PROFILE/DATASET/ROW.json`` (:mod:`eval.table_eval`) and writes, in that folder:

* ``table.md`` and ``table.json``: the ellipse table (Table SOF or SOE, every column, our row
  beside the paper's), the bounding-box MR table (Table bboxIoU), the standard COCO AP table
  (pixel IoU of the rasterised ellipses), the training budget of every row, and the paper's
  ordering checked metric by metric;
* ``curves.png``: precision-recall and miss-rate-vs-FPPI curves per method at the default IoU;
* ``qualitative.png``: the same test images with each method's ellipses (when the run folders'
  ``test_predictions.json`` and the test images are there).

The box table (``MRbox``, against the GT ellipses' enclosing boxes): the paper's "-bbox" detectors
are box outputs trained on whole-object boxes. Mask R-CNN-bbox is Mask R-CNN+'s box branch (whole
boxes; trained jointly with its mask branch here), shown beside the enclosing boxes of Mask R-CNN+'s
ellipses. The box heads of DeepParts+, SENet+ and Ellipse R-CNN regress the visible part, so their
whole-object boxes are the enclosing boxes of their predicted ellipses (as the paper does for
Ellipse R-CNN).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from quadric_slam.scene_io import atomic_write_json, atomic_write_text

from .metrics import _header
from .table_rows import (BOX_MR_COLUMNS, BOX_TABLE_ROWS, DATASETS, PAPER_BOX_MR, ROWS, row_by_key)

#: The paper's ladder: (row, the row it adds a part to, the part's name).
LADDER = (("ellipse_rcnn_minus_r", "ellipse_rcnn_minus", "R (feature-region refinement)"),
          ("deepparts_plus", "ellipse_rcnn_minus_r", "O as DeepParts+ (45 occlusion patterns)"),
          ("senet_plus", "ellipse_rcnn_minus_r", "A as SENet+ (attention from the refined features)"),
          ("ellipse_rcnn_star", "deepparts_plus", "A on top of O (U-Net latent attention)"),
          ("ellipse_rcnn_star", "senet_plus", "O on top of A (U-Net occlusion head)"),
          ("ellipse_rcnn", "ellipse_rcnn_star", "concatenation of f_e with f_c"),
          ("ellipse_rcnn", "mask_rcnn_plus", "Ellipse R-CNN over Mask R-CNN+"))
STANDARD_COLUMNS = ("AP50", "AP75", "AP50:95")


def _higher_is_better(key: str) -> bool:
    return key.startswith("AP")


def _fmt(x) -> str:
    return "–" if x is None else f"{x:.1f}"


def _marks(marks) -> list[str]:
    return ["--"] * 3 if marks is None else ["✓" if m else "" for m in marks]


def load_rows(folder: Path) -> dict[str, dict]:
    """Evaluated rows of a results folder, keyed by row, in the paper's row order."""
    out = {}
    for row in ROWS:
        f = folder / f"{row.key}.json"
        if f.is_file():
            out[row.key] = json.loads(f.read_text())
    return out


def compare(ours: dict, base: dict, columns) -> dict:
    """Per column: the difference ``ours - base`` and whether ``ours`` is better."""
    out = {}
    for k in columns:
        a, b = ours.get(k), base.get(k)
        if a is None or b is None:
            out[k] = {"delta": None, "better": None}
        else:
            out[k] = {"delta": a - b, "better": bool(a > b if _higher_is_better(k) else a < b)}
    return out


def ordering_checks(rows: dict[str, dict], columns) -> list[dict]:
    """The paper's claims that each added part helps, checked metric by metric."""
    checks = []
    for row, base, part in LADDER:
        if row not in rows or base not in rows:
            continue
        cmp = compare(rows[row]["metrics"], rows[base]["metrics"], columns)
        wins = [k for k, v in cmp.items() if v["better"]]
        checks.append({"row": row, "base": base, "part": part, "per_metric": cmp, "wins": len(wins),
                       "of": sum(v["better"] is not None for v in cmp.values())})
    return checks


def ellipse_table_md(rows: dict[str, dict], dataset: str) -> str:
    spec = DATASETS[dataset]
    cols = spec["columns"]
    head = "| Method | R | O | A | | " + " | ".join(_header(k) for k in cols) + " |"
    rule = "|---|:-:|:-:|:-:|---|" + "|".join("---:" for _ in cols) + "|"
    lines = [head, rule]
    for row in ROWS:
        if row.key not in spec["paper"] and row.key not in rows:
            continue
        marks = " | ".join(_marks(row.marks))
        if row.key in rows:
            m = rows[row.key]["metrics"]
            lines.append(f"| {row.name} | {marks} | ours | " + " | ".join(_fmt(m.get(k)) for k in cols) + " |")
        else:
            lines.append(f"| {row.name} | {marks} | ours (not trained yet) | " + " | ".join("–" for _ in cols) + " |")
        if row.key in spec["paper"]:
            lines.append("| | | | | *paper* | " + " | ".join(f"*{v:.1f}*" for v in spec["paper"][row.key]) + " |")
    return "\n".join(lines)


def box_table_md(rows: dict[str, dict], dataset: str) -> str:
    head = "| Method | (boxes of) | | " + " | ".join(_header(k) for k in BOX_MR_COLUMNS) + " |"
    lines = [head, "|---|---|---|" + "|".join("---:" for _ in BOX_MR_COLUMNS) + "|"]

    def cells(m: dict | None) -> str:
        return " | ".join(_fmt(m.get(k)) if m else "–" for k in BOX_MR_COLUMNS)

    for name, key in BOX_TABLE_ROWS.items():
        doc = rows.get(key, {})
        if "box_output" in doc:  # a box head on whole-object boxes: its own outputs are the -bbox detector
            lines.append(f"| {name} | {row_by_key(key).name}, box head | ours | {cells(doc['box_output'])} |")
            lines.append(f"| | {row_by_key(key).name}, ellipses | ours | {cells(doc['metrics'])} |")
        else:
            lines.append(f"| {name} | {row_by_key(key).name} | ours | {cells(doc.get('metrics'))} |")
        lines.append("| | | *paper* | " + " | ".join(f"*{v:.1f}*" for v in PAPER_BOX_MR[name][dataset]) + " |")
    if "mask_rcnn_visible" in rows:
        m = rows["mask_rcnn_visible"]["metrics"]
        lines.append("| Mask R-CNN* (appendix) | Mask R-CNN* | ours | "
                     + " | ".join(_fmt(m.get(k)) for k in BOX_MR_COLUMNS) + " |")
    return "\n".join(lines)


def standard_table_md(rows: dict[str, dict]) -> str:
    lines = ["| Method | " + " | ".join(f"{k} (pixel IoU)" for k in STANDARD_COLUMNS)
             + " | AP<sub>50:95</sub> (ellipse IoU) |",
             "|---|" + "|".join("---:" for _ in STANDARD_COLUMNS) + "|---:|"]
    for row in ROWS:
        if row.key in rows:
            s, m = rows[row.key]["standard"], rows[row.key]["metrics"]
            lines.append(f"| {row.name}{' (' + row.parts + ')' if row.parts else ''} | "
                         + " | ".join(_fmt(s.get(k)) for k in STANDARD_COLUMNS) + f" | {_fmt(m.get('AP50:95'))} |")
    return "\n".join(lines)


def budget_md(rows: dict[str, dict]) -> str:
    lines = ["| Method | iterations | batch | optimizer, lr | device, threads | images/s | wall (min) "
             "| ms/image (test) |",
             "|---|---:|---:|---|---|---:|---:|---:|"]
    for row in ROWS:
        if row.key not in rows:
            continue
        d = rows[row.key]
        t, c = d["training"], d["train_config"]
        wall = t.get("wall_seconds")
        lines.append(f"| {row.name} (`{row.key}`) | {t.get('iterations')} | {t.get('batch_size')} | "
                     f"{c.get('optimizer')}, {c.get('lr')} | {t.get('device')}, {t.get('threads')} | "
                     f"{_fmt(t.get('images_per_sec'))} | {_fmt(None if wall is None else wall / 60)} | "
                     f"{_fmt(d.get('ms_per_image'))} |")
    return "\n".join(lines)


def checks_md(checks: list[dict]) -> str:
    lines = []
    for c in checks:
        worse = [k for k, v in c["per_metric"].items() if v["better"] is False]
        lines.append(f"- **{c['part']}** ({row_by_key(c['row']).name} `{c['row']}` vs `{c['base']}`): better on "
                     f"{c['wins']} of {c['of']} metrics"
                     + (f"; worse on {', '.join(_header(k) for k in worse)}" if worse else "") + ".")
    return "\n".join(lines) if lines else "(too few rows evaluated to check the ordering)"


def table_3d_md(doc: dict) -> str:
    """The 3D table (scripts/eval_3d.py's JSON) as rows of the three errors beside the paper's."""
    lines = ["| Method | rotation (deg) | position (cm) | size (%) | long axis, elongated kinds (deg) | recall |",
             "|---|---:|---:|---:|---:|---:|"]
    for r in doc["rows"]:
        m, s = r["summary"]["mean"], r["summary"]
        long_axis = s.get("elongated_mean", {}).get("long_axis_error_deg") if s.get("elongated_mean") else None
        lines.append(f"| {r['label']} | {_fmt(m['rotation_error_deg'])} | {m['position_error_cm']:.2f} | "
                     f"{_fmt(m['size_error_percent'])} | {_fmt(long_axis)} | "
                     f"{_fmt(None if s['recall'] is None else 100 * s['recall'])} % |")
    for name, v in doc.get("paper", {}).items():
        lines.append(f"| *paper: {name}* | *{v['rotation_error_deg']}* | *{v['position_error_cm']}* | "
                     f"*{v['size_error_percent']}* | | |")
    return "\n".join(lines)


def plot_curves(rows: dict[str, dict], out: Path, title: str) -> None:
    """PR and MR-FPPI curves of every evaluated row, side by side (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.5))
    for row in ROWS:
        if row.key not in rows:
            continue
        c = rows[row.key]["curves"]
        ax1.plot(c["recall"], c["precision"], label=row.label)
        fppi = np.maximum(np.asarray(c["fppi"], float), 1e-3)
        ax2.plot(fppi, c["miss_rate"], label=row.label)
    iou = next(iter(rows.values()))["curves_iou"]
    ax1.set(xlabel="recall", ylabel="precision", xlim=(0, 1), ylim=(0, 1.01),
            title=f"precision-recall, ellipse IoU {iou}")
    ax2.set(xscale="log", yscale="log", xlabel="false positives per image", ylabel="miss rate", xlim=(1e-2, 10),
            ylim=(0.05, 1.0), title=f"miss rate vs FPPI, ellipse IoU {iou}")
    for ax in (ax1, ax2):
        ax.grid(True, which="both", alpha=0.3)
    ax2.axvspan(1e-2, 1.0, color="0.9", zorder=0)  # the FPPI range of the log-average miss rate
    ax1.legend(fontsize=7, loc="lower left")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    tmp = out.with_name(out.name + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(out)


def render_tables(profile: str, dataset: str, results: Path, runs: Path | None = None,
                  data: Path | None = None) -> dict:
    """Write ``table.md``, ``table.json``, ``curves.png`` (and ``qualitative.png``) for one profile
    and dataset; returns the JSON document."""
    folder = results / profile / dataset
    rows = load_rows(folder)
    spec = DATASETS[dataset]
    checks = ordering_checks(rows, spec["columns"])
    doc = {"profile": profile, "dataset": dataset, "paper_table": spec["table"], "columns": list(spec["columns"]),
           "rows": {k: {"method": v["method"], "marks": v["marks"], "metrics": {c: v["metrics"].get(c) for c in
                                                                                   spec["columns"]},
                        "paper": dict(zip(spec["columns"], spec["paper"][k])) if k in spec["paper"] else None,
                        "box_mr": {c: v["metrics"].get(c) for c in BOX_MR_COLUMNS},
                        "box_output_mr": v.get("box_output"), "standard": v["standard"],
                        "training": v["training"], "weights_sha256": v["weights_sha256"]}
                    for k, v in rows.items()},
           "ordering_checks": checks}
    if not rows:
        raise ValueError(f"no evaluated rows in {folder} (run: python -m eval tables evaluate --profile {profile} "
                         f"--dataset {dataset})")
    budget = next(iter(rows.values()))["train_config"]
    md = [f"# {spec['table']}: this project ({profile} profile) beside the paper", "",
          f"Command: `make tables PROFILE={profile}` (or `python -m eval tables all --profile {profile} --dataset "
          f"{dataset}`). Test split: `{next(iter(rows.values()))['set']}` "
          f"({next(iter(rows.values()))['n_images']} images). Budget of every row: {budget['max_iters']} iterations "
          f"of batch {budget['batch_size']} ({budget['optimizer']}, lr {budget['lr']}, steps at "
          f"{budget['lr_steps']} of the run), from random initialisation (the paper starts from COCO weights).", "",
          "## Ellipse metrics", "", ellipse_table_md(rows, dataset), "",
          "AP higher is better, MR lower is better; percent. ★: mean over the preset's thresholds; Θ: angle "
          "criterion (degrees) at the default IoU.", "",
          "## Does each part help? (the paper's ordering, metric by metric)", "", checks_md(checks), "",
          "## Bounding-box miss rate (Table bboxIoU)", "", box_table_md(rows, dataset), "",
          "Boxes against the GT ellipses' enclosing boxes. \"box head\": the row's own box outputs (Mask R-CNN+'s "
          "box branch regresses whole-object boxes: the paper's Mask R-CNN-bbox, here trained jointly with the "
          "mask branch); \"ellipses\" and the other rows: the enclosing boxes of the predicted whole-object "
          "ellipses (the other rows' box heads regress the visible part).", "",
          "## Standard COCO AP", "", standard_table_md(rows), "",
          "Pixel IoU: the ellipses rasterised on the image (pixel centres), as the paper's Table fddbStandard.", "",
          "## Training budget per row", "", budget_md(rows), "",
          "Wall time and test ms/image as they ran (other runs may have shared the machine); a quiet speed "
          "benchmark is `scripts/bench_detector.py`.", ""]
    t3d = folder / "table_3d.json"
    if t3d.is_file():
        md += ["## 3D (Table 3D), the same-budget models", "", table_3d_md(json.loads(t3d.read_text())), "",
               f"`{json.loads(t3d.read_text()).get('command', '')}`; 24 settings; details in `table_3d.md`.", ""]
    md += [
          "![curves](curves.png)", ""]
    plot_curves(rows, folder / "curves.png", f"{spec['table']}, {profile} profile")
    if runs is not None and data is not None:
        from .table_figure import qualitative_figure

        if qualitative_figure(rows, runs / profile / dataset, data / "test" / "annotations.json",
                              folder / "qualitative.png"):
            md += ["![qualitative](qualitative.png)", "",
                   "The same test images, one row per method: predicted ellipses (score >= 0.5) in magenta, the "
                   "ground truth in thin cyan.", ""]
    atomic_write_json(folder / "table.json", doc)
    atomic_write_text(folder / "table.md", "\n".join(md))
    return doc
