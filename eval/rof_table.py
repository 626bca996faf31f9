"""``python -m eval rof-table``: Table ROF (``tab:real``) from ``real-photos`` results beside the paper's rows.

```
python -m eval rof-table --results A/metrics.json B/metrics.json ... \
       --labels "Mask R-CNN+" "Ellipse R-CNN" ... --out results/tables/cpu/rof/table.md
```

Each ``--results`` file is a ``metrics.json`` of ``python -m eval real-photos`` (on the ACFR
val split); ``--labels`` names its row (default: the name of the file's folder). A label is
matched to the paper's row by row key (``ellipse_rcnn``), label (``"Ellipse R-CNN- R"``) or name
(``eval.table_rows.ROWS``); a label with no paper row is shown without one. Writes ``--out``
(Markdown) and the same path with ``.json``.

Columns: AP_star, AP_70, AP_80, MR_star, MR_70, MR_80 (ellipse IoU 0.70:0.90, percent), F1 at
the real-photos score threshold and box IoU (ours only; percent) and AP^Theta_star (ours:
"undefined (circles)" on ACFR, whose annotations are circles). Each cell: our row, with the
paper's row below it in italics, as the SOF/SOE tables.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from quadric_slam.errors import InputError, run_command
from quadric_slam.scene_io import atomic_write_json, atomic_write_text

from .metrics import _header
from .table_rows import PAPER_ROF, ROF_COLUMNS, ROWS, TableRow

#: our columns from metrics.json ``ellipse_metrics`` (percent), then F1 and AP^Theta_star
ELLIPSE_COLUMNS = ("AP_star", "AP@0.70", "AP@0.80", "MR_star", "MR@0.70", "MR@0.80")
F1_COLUMN = "F1"
THETA_COLUMN = "AP_theta_star"
COLUMNS = (*ELLIPSE_COLUMNS, F1_COLUMN, THETA_COLUMN)


def paper_row(label: str) -> TableRow | None:
    """The paper's ROF row a label names (row key, then label, then a name naming one row), or None."""
    for attr in ("key", "label"):
        for r in ROWS:
            if getattr(r, attr) == label and r.key in PAPER_ROF:
                return r
    hits = [r for r in ROWS if r.name == label and r.key in PAPER_ROF]
    return hits[0] if len(hits) == 1 else None


def paper_values(row: TableRow | None) -> dict:
    """The paper's ROF numbers of a row keyed as :data:`COLUMNS` (F1: None, the paper has none)."""
    if row is None:
        return {}
    vals = dict(zip(ROF_COLUMNS, PAPER_ROF[row.key]))
    return {**{k: vals[k] for k in ELLIPSE_COLUMNS}, F1_COLUMN: None, THETA_COLUMN: vals["AP_theta_star"]}


def load_results(path: str | Path) -> dict:
    """A real-photos ``metrics.json``, checked for what the table needs; :class:`InputError` if not."""
    path = Path(path)
    try:
        m = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(str(path), None, None, "no such file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(str(path), None, None, f"not a readable JSON file ({e})") from None
    if not isinstance(m, dict) or not isinstance(m.get("at_threshold"), dict):
        raise InputError(str(path), None, "at_threshold", "missing (not a metrics.json of python -m eval real-photos)")
    if not isinstance(m.get("ellipse_metrics"), dict):
        raise InputError(str(path), None, "ellipse_metrics",
                         "missing (a box-only split has no ellipse metrics; Table ROF needs the ACFR split)")
    for k in ELLIPSE_COLUMNS:
        if k not in m["ellipse_metrics"]:
            raise InputError(str(path), None, f"ellipse_metrics.{k}", "missing")
    return m


def our_values(m: dict) -> dict:
    """Our cells of one metrics.json keyed as :data:`COLUMNS` (percent; F1 converted from a fraction)."""
    em = m["ellipse_metrics"]
    f1 = m["at_threshold"].get("f1")
    theta = em.get(THETA_COLUMN)
    return {**{k: em[k] for k in ELLIPSE_COLUMNS}, F1_COLUMN: None if f1 is None else 100.0 * f1, THETA_COLUMN: theta}


def budget_text(m: dict) -> str:
    """``"N iterations of batch B, crops C px"`` from the metrics' ``budget`` (or the weights' metadata)."""
    b = m.get("budget")
    if b is None and m.get("weights") and Path(m["weights"]).is_file():
        from detector.weights_io import read_weights_config

        from .real_photos import weights_budget
        try:
            b = weights_budget(read_weights_config(m["weights"])[1])
        except InputError:
            b = None
    if not b or b.get("iterations") is None:
        return "unknown (no training metadata in the weights' JSON)"
    text = f"{b['iterations']} iterations"
    if b.get("batch_size"):
        text += f" of batch {b['batch_size']}"
    text += f", crops of {b['crop_size']} px" if b.get("crop_size") else ", whole images"
    if b.get("train_set"):
        text += f" (train set `{b['train_set']}`)"
    return text


def _cell(v) -> str:
    if v is None:
        return "–"
    return v if isinstance(v, str) else f"{v:.1f}"


def _marks(row: TableRow | None) -> list[str]:
    if row is None or row.marks is None:
        return ["--"] * 3 if row is not None else [""] * 3
    return ["✓" if x else "" for x in row.marks]


def column_title(key: str, f1_iou: float | None = None) -> str:
    if key == F1_COLUMN:
        return "F1" + ("" if f1_iou is None else f"@{f1_iou:g}")
    return _header(key)


def rof_table(entries: list[tuple[str, dict]]) -> tuple[str, dict]:
    """``(markdown, json object)`` of Table ROF for ``(label, metrics.json object)`` pairs."""
    rows_json = []
    sets = sorted({m.get("set", "?") for _, m in entries})
    thr = sorted({(m["at_threshold"].get("score_thresh"), m["at_threshold"].get("iou")) for _, m in entries})
    f1_iou = thr[0][1] if len(thr) == 1 else None
    head = "| Method | R | O | A | | " + " | ".join(column_title(k, f1_iou) for k in COLUMNS) + " |"
    rule = "|---|:-:|:-:|:-:|---|" + "|".join("---:" for _ in COLUMNS) + "|"
    lines = [head, rule]
    budgets = []
    for label, m in entries:
        row = paper_row(label)
        ours, paper = our_values(m), paper_values(row)
        lines.append(f"| {label} | " + " | ".join(_marks(row)) + " | ours | "
                     + " | ".join(_cell(ours[k]) for k in COLUMNS) + " |")
        if paper:
            lines.append("| | | | | *paper* | " + " | ".join("–" if paper[k] is None else f"*{paper[k]:.1f}*"
                                                            for k in COLUMNS) + " |")
        budgets.append(f"- **{label}**: {budget_text(m)}; weights `{m.get('weights')}`"
                       + (f" (sha256 {m['weights_sha256']})" if m.get("weights_sha256") else ""))
        rows_json.append({"label": label, "paper_row": None if row is None else row.key, "ours": ours,
                          "paper": paper or None, "budget": budget_text(m), "weights": m.get("weights"),
                          "set": m.get("set"), "n_images": m.get("n_images"), "split_kind": m.get("split_kind"),
                          "at_threshold": m["at_threshold"], "timing": m.get("timing")})
    n_images = sorted({m.get("n_images") for _, m in entries}, key=str)
    thr_text = (f"score >= {thr[0][0]:g}, box IoU >= {thr[0][1]:g}" if len(thr) == 1
                else "thresholds differ between rows: " + ", ".join(f"score >= {s:g} / IoU >= {i:g}" for s, i in thr))
    circles = all(m.get("split_kind") == "circles" for _, m in entries)
    md = [
        "# Table ROF (tab:real): this project beside the paper", "",
        "Command: `python -m eval real-photos` per row, then `python -m eval rof-table`. Test split: "
        + ", ".join(f"`{s}`" for s in sets) + f" ({', '.join(str(n) for n in n_images)} images).", "",
        "The paper's ROF test set (215 crops of heavily occluded clusters from MinneApple and ACFR, "
        "human-annotated ellipses) is not available; our rows are on the ACFR apple val split, whose annotations "
        "are circles. The numbers are therefore not the same experiment: compare the ordering of the rows, not "
        "the values.", "",
        "\n".join(lines), "",
        "AP higher is better, MR lower is better; percent. ★: mean over ellipse IoU 0.70:0.05:0.90 (AP, MR). "
        f"F1 (ours only): at {thr_text}, the predicted ellipse's axis-aligned box (Eq. 4) against the GT circle's "
        "box, both clipped to the image; the paper reports no F1.", "",
        ("AP<sup>Θ</sup><sub>★</sub> is *undefined (circles)* for our rows: every ACFR annotation is a circle "
         "(a = b), which has no axis angle, so an angle error and AP<sup>Θ</sup> cannot be computed. The paper's "
         "column is from its own ellipse annotations, whose angles it calls noisy for near-circular fruit."
         if circles else
         "AP<sup>Θ</sup><sub>★</sub>: over angle error 45 to 5 degrees in steps of 10 at ellipse IoU 0.7."), "",
        "## Budget (from each weights file's JSON metadata)", "", *budgets, "",
    ]
    obj = {"table": "ROF (tab:real)", "columns": list(COLUMNS), "sets": sets, "thresholds": thr_text,
           "rows": rows_json}
    return "\n".join(md), obj


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m eval rof-table", description=__doc__.split("\n")[0])
    p.add_argument("--results", nargs="+", required=True, help="metrics.json files of python -m eval real-photos")
    p.add_argument("--labels", nargs="+", help="one row name per results file (default: each file's folder name)")
    p.add_argument("--out", required=True, help="the Markdown table (the .json is written beside it)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def body() -> int:
        labels = args.labels or [Path(r).resolve().parent.name for r in args.results]
        if len(labels) != len(args.results):
            raise InputError("command line", "--labels", None,
                             f"{len(labels)} labels for {len(args.results)} results files (one each)")
        entries = [(label, load_results(r)) for label, r in zip(labels, args.results)]
        md, obj = rof_table(entries)
        out = Path(args.out)
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_text(out, md)
            atomic_write_json(out.with_suffix(".json"), obj)
        except OSError as e:
            print(f"error: cannot write {e.filename or out}: {e.strerror}", file=sys.stderr)
            return 1
        print(f"wrote {out} and {out.with_suffix('.json')}")
        return 0

    return run_command("python -m eval rof-table", body)


if __name__ == "__main__":
    sys.exit(main())
