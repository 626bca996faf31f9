"""``python -m eval <command> ...``: dataset generation, metrics and tables.

Each command lives in its own module with a ``main(argv) -> int``; this file only
dispatches, importing the command's module lazily.
"""
from __future__ import annotations

import importlib
import sys

COMMANDS = {
    "metrics": ("eval.metrics_cli", "evaluate a predictions file against a COCO+ellipse set"),
    "generate-soe": ("eval.soe", "generate the SOE set (synthetic occluded ellipses)"),
    "generate-fruit": ("eval.fruit_scenes", "generate fruit scenes (SOF analogue, 3D test sets)"),
    "contact-sheet": ("eval.contact_sheet", "draw a grid of samples with their ground-truth ellipses"),
    "regression-study": ("eval.regression_study",
                         "the regression-strategy study of Fig. 7 ((a)-(e), unoccluded and occluded)"),
    "tables": ("eval.tables", "train, evaluate and tabulate every row of the paper's 2D tables (make tables)"),
    "fddb-table": ("eval.fddb_table", "Table FDDB: three rows x ten folds, trained and rendered beside the paper"),
    "fddb-cv": ("eval.fddb", "FDDB 10-fold cross-validation (train on nine folds, test on the tenth; Table FDDB)"),
    "real-photos": ("eval.real_photos", "run a detector on a split of real photos (ACFR apples, Pear640) and score it"),
    "calibrate-scores": ("eval.score_calibration",
                         "fit the detector's score calibration (0.5 = best F1) on validation photos"),
    "rof-table": ("eval.rof_table", "Table ROF (tab:real): real-photos metrics beside the paper's rows"),
    "fuzz-inputs": ("eval.input_fuzz",
                    "hostile-input fuzzing of localize, detector detect and eval metrics (the exit-2 promise)"),
}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        print("usage: python -m eval <command> [options]\n\ncommands:")
        for name, (_, help_text) in COMMANDS.items():
            print(f"  {name:16s} {help_text}")
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    module = importlib.import_module(COMMANDS[argv[0]][0])
    return int(module.main(argv[1:]) or 0)


if __name__ == "__main__":
    sys.exit(main())
