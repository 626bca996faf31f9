"""The rows of the paper's 2D tables (SOE ``tab:ellipse``, SOF ``tab:ue``, ROF ``tab:real``, box MR
``tab:bboxIoU``) as detector configurations, the paper's numbers for each, and the training profiles.

Every row is one model of this project: Mask R-CNN+ / Mask R-CNN* are the baselines of
:mod:`detector.baselines`; the others are switches of the one Ellipse R-CNN
(:class:`detector.config.ModelConfig`). The concatenation of f_e with f_c is the full model's
last step (the paper's ``*`` row lacks it), so every row below the full model classifies on
f_c alone. The uncertainty head (beyond the paper) is on in every Ellipse R-CNN row: its loss
trains only the scales (the residuals are detached), so it does not change what the rows compare.

Profiles (the same budget for every row of a profile):

* ``cpu``: what fits this project's 2-core CPU: AdamW (lr 1e-3, 100 warm-up iterations), batch 8,
  ``CPU_ITERS[dataset]`` iterations with the learning rate divided by 10 at 75 % and 92 %; the lean
  ResNet-18 / 64-channel FPN of ``detector/configs/fruit_cpu.json``.
* ``paper``: the paper's schedule (Sec. V-B), for a GPU: SGD with lr 1e-3; SOF 20,000 iterations
  then 10,000 at 1e-4; SOE lr divided by 5 every 20,000 iterations to 50,000. Batch 8, mixed
  precision on CUDA; under ``torchrun`` data-parallel over every GPU.
"""
from __future__ import annotations

from dataclasses import dataclass, field

#: The cpu profile's budget per dataset (iterations of batch 8). SOE is far harder (every ellipse
#: 30-60 % visible, same-tone clusters), so it gets 1.5x SOF's budget: 7 rows x 1,200 iterations is
#: what two 1-thread queues on this 2-core CPU finish in about 1.5 hours.
CPU_ITERS = {"sof": 800, "soe": 1200}


@dataclass(frozen=True)
class TableRow:
    """One method: its key (run folder name), the paper's name, the R/O/A marks, and the model
    config fields that make it."""

    key: str
    name: str
    marks: tuple[bool, bool, bool] | None  # (R, O, A); None for the Mask R-CNN baselines ("--")
    model: dict = field(default_factory=dict)

    @property
    def parts(self) -> str:
        """The R/O/A marks as letters ("ROA", "R", ""; "" for the Mask R-CNN baselines)."""
        return "" if self.marks is None else "".join("ROA"[i] for i, x in enumerate(self.marks) if x)

    @property
    def label(self) -> str:
        """The name with its parts, e.g. "Ellipse R-CNN- R" (figure legends)."""
        return f"{self.name} {self.parts}" if self.parts else self.name


_NO_CONCAT = {"concat_ellipse_features": False}

ROWS: tuple[TableRow, ...] = (
    TableRow("mask_rcnn_plus", "Mask R-CNN+", None, {"architecture": "mask_rcnn_plus"}),
    TableRow("ellipse_rcnn_minus", "Ellipse R-CNN-", (False, False, False),
             {"refine_region": False, "occlusion_head": False, "attention": False, **_NO_CONCAT}),
    TableRow("ellipse_rcnn_minus_r", "Ellipse R-CNN-", (True, False, False),
             {"refine_region": True, "occlusion_head": False, "attention": False, **_NO_CONCAT}),
    TableRow("deepparts_plus", "DeepParts+", (True, True, False),
             {"occlusion_head": True, "attention": False, "deepparts_patterns": 45, **_NO_CONCAT}),
    TableRow("senet_plus", "SENet+", (True, False, True),
             {"occlusion_head": False, "attention": True, **_NO_CONCAT}),
    TableRow("ellipse_rcnn_star", "Ellipse R-CNN*", (True, True, True),
             {"occlusion_head": True, "attention": True, **_NO_CONCAT}),
    TableRow("ellipse_rcnn", "Ellipse R-CNN", (True, True, True), {}),
    TableRow("mask_rcnn_visible", "Mask R-CNN*", None, {"architecture": "mask_rcnn_visible"}),
)
ROW_KEYS = tuple(r.key for r in ROWS)
#: Training order: the 3D table's pair first, then the ablation ladder, the appendix model last.
TRAIN_ORDER = ("mask_rcnn_plus", "ellipse_rcnn", "ellipse_rcnn_minus", "ellipse_rcnn_minus_r", "senet_plus",
               "deepparts_plus", "ellipse_rcnn_star", "mask_rcnn_visible")

#: The paper's ellipse tables, percent, keyed as eval.metrics.compute_metrics.
PAPER_SOF = {
    "mask_rcnn_plus": (25.7, 59.7, 20.3, 78.3, 46.6, 84.1, 25.6, 43.0, 27.6),
    "ellipse_rcnn_minus": (30.3, 66.2, 25.1, 74.3, 38.4, 79.5, 34.9, 54.9, 39.7),
    "ellipse_rcnn_minus_r": (35.4, 73.8, 33.9, 69.5, 27.2, 74.3, 46.1, 64.3, 53.7),
    "deepparts_plus": (38.3, 79.6, 36.2, 65.9, 23.4, 70.4, 52.2, 70.9, 59.2),
    "senet_plus": (38.9, 78.9, 36.9, 65.4, 22.9, 71.9, 53.5, 71.8, 61.3),
    "ellipse_rcnn_star": (40.0, 81.4, 37.8, 64.2, 21.2, 68.0, 54.2, 73.7, 63.7),
    "ellipse_rcnn": (41.2, 83.9, 39.0, 63.4, 19.0, 68.5, 56.4, 76.5, 66.8),
}
SOF_COLUMNS = ("AP_star", "AP@0.70", "AP@0.80", "MR_star", "MR@0.70", "MR@0.80", "AP_theta_star", "APtheta@45",
               "APtheta@25")
PAPER_SOE = {
    "mask_rcnn_plus": (30.4, 66.8, 27.1, 74.5, 40.0, 79.5, 23.7, 39.1, 55.2, 47.2),
    "ellipse_rcnn_minus": (37.1, 73.2, 36.7, 67.9, 30.1, 68.0, 34.2, 50.6, 44.0, 38.3),
    "ellipse_rcnn_minus_r": (44.9, 83.1, 48.1, 62.4, 23.2, 69.9, 43.6, 65.2, 35.9, 27.1),
    "deepparts_plus": (47.5, 85.7, 53.6, 58.3, 17.9, 54.7, 47.7, 69.5, 31.6, 23.7),
    "senet_plus": (48.0, 86.5, 53.9, 57.7, 16.8, 55.0, 48.1, 71.1, 30.5, 22.2),
    "ellipse_rcnn_star": (49.2, 88.1, 56.0, 55.2, 15.5, 53.0, 49.9, 73.7, 27.3, 20.9),
    "ellipse_rcnn": (51.5, 89.9, 58.9, 53.8, 13.3, 50.9, 52.3, 76.8, 24.7, 18.5),
}
SOE_COLUMNS = ("AP_star", "AP@0.75", "AP@0.85", "MR_star", "MR@0.75", "MR@0.85", "AP_theta_star", "APtheta@10",
               "MR_theta_star", "MRtheta@4")
#: Table ROF (tab:real), real occluded fruit, percent, the same columns as SOF (AP/MR over ellipse
#: IoU 0.70:0.90, AP^Theta over 45:5 deg at IoU 0.7). The paper has no Mask R-CNN* row here.
PAPER_ROF = {
    "mask_rcnn_plus": (33.4, 59.8, 34.2, 69.6, 44.1, 69.2, 20.0, 34.8, 20.6),
    "ellipse_rcnn_minus": (36.1, 64.1, 37.1, 67.0, 39.9, 66.4, 24.5, 40.5, 25.9),
    "ellipse_rcnn_minus_r": (40.5, 68.6, 42.0, 63.5, 34.7, 61.6, 31.0, 49.7, 33.2),
    "deepparts_plus": (43.2, 74.5, 44.4, 61.4, 29.2, 59.2, 34.8, 53.6, 37.6),
    "senet_plus": (43.9, 74.0, 46.5, 60.9, 28.5, 59.7, 36.9, 55.1, 39.7),
    "ellipse_rcnn_star": (44.6, 76.4, 49.2, 59.1, 26.3, 56.2, 38.6, 57.8, 42.8),
    "ellipse_rcnn": (45.8, 78.2, 48.9, 58.1, 24.6, 56.9, 40.7, 60.0, 44.2),
}
ROF_COLUMNS = SOF_COLUMNS
#: Table bboxIoU (MR over box IoU 0.70:0.90): rows -> {dataset: (MR_star, MR70, MR80)}.
PAPER_BOX_MR = {
    "Mask R-CNN-bbox": {"soe": (57.9, 24.2, 58.6), "sof": (68.8, 29.7, 74.3)},
    "DeepParts-bbox": {"soe": (40.2, 13.3, 29.0), "sof": (64.2, 22.3, 68.3)},
    "SENet-bbox": {"soe": (38.6, 11.8, 27.6), "sof": (63.5, 21.7, 68.2)},
    "Ellipse R-CNN": {"soe": (33.8, 6.6, 25.1), "sof": (61.0, 17.5, 66.8)},
}
BOX_MR_COLUMNS = ("MRbox_star", "MRbox@0.70", "MRbox@0.80")

#: Which model's whole-object boxes stand for each row of the box table (see eval.table_render).
BOX_TABLE_ROWS = {"Mask R-CNN-bbox": "mask_rcnn_plus", "DeepParts-bbox": "deepparts_plus",
                  "SENet-bbox": "senet_plus", "Ellipse R-CNN": "ellipse_rcnn"}
#: Rows whose box head regresses whole-object boxes: their own box outputs are scored too (the
#: paper's Mask R-CNN-bbox is Mask R-CNN's box branch); every other row's box head regresses the
#: visible part, so its whole-object boxes are the enclosing boxes of its ellipses.
WHOLE_BOX_ROWS = ("mask_rcnn_plus",)

#: Per dataset: its folder, metrics preset, the paper's rows, and ``rows``: what "all rows" trains
#: (the paper's rows of that table; the appendix's Mask R-CNN* on the fruit scenes only).
DATASETS = {"sof": {"data": "data/fruit", "preset": "sof", "paper": PAPER_SOF, "columns": SOF_COLUMNS,
                    "table": "Table SOF (tab:ue)", "rows": TRAIN_ORDER},
            "soe": {"data": "data/soe", "preset": "soe", "paper": PAPER_SOE, "columns": SOE_COLUMNS,
                    "table": "Table SOE (tab:ellipse)",
                    "rows": tuple(k for k in TRAIN_ORDER if k in PAPER_SOE)}}

# fields shared by both profiles (the lean network of detector/configs/fruit_cpu.json)
_LEAN_MODEL = {"box_batch_size_per_image": 64, "rpn_pre_nms_top_n_train": 300, "rpn_post_nms_top_n_train": 150}
_COMMON = {"batch_size": 8, "augment": True, "flip_prob": 0.5, "rotation_prob": 0.5, "max_rotation_deg": 180.0,
           "max_shift_frac": 0.1, "seed": 0, "num_workers": 0, "amp": True, "cache_images": True, "log_every": 20,
           "val_max_images": 100}


def profile_train_config(profile: str, dataset: str, row: TableRow) -> dict:
    """The ``TrainConfig`` dict (``detector.config.TrainConfig.from_dict``) of one row under a profile."""
    if profile not in ("cpu", "paper"):
        raise ValueError(f"unknown profile {profile!r} (cpu or paper)")
    if dataset not in DATASETS:
        raise ValueError(f"unknown dataset {dataset!r} ({', '.join(DATASETS)})")
    model = {**_LEAN_MODEL, **row.model}
    if profile == "cpu":
        sched = {"optimizer": "adamw", "lr": 1e-3, "weight_decay": 1e-4, "warmup_iters": 100, "warmup_factor": 0.01,
                 "lr_steps": [0.75, 0.92], "lr_gamma": 0.1, "max_iters": CPU_ITERS[dataset], "grad_clip_norm": 10.0,
                 "val_every_iters": CPU_ITERS[dataset] // 2, "checkpoint_every": 200}
        if dataset == "soe":
            sched["cache_images"] = False  # 15,000 images: decode on the fly
    elif dataset == "sof":
        sched = {"optimizer": "sgd", "lr": 1e-3, "momentum": 0.9, "weight_decay": 1e-4, "warmup_iters": 500,
                 "warmup_factor": 0.001, "lr_steps": [20000 / 30000], "lr_gamma": 0.1, "max_iters": 30000,
                 "grad_clip_norm": 10.0, "val_every_iters": 5000, "checkpoint_every": 1000}
    else:
        sched = {"optimizer": "sgd", "lr": 1e-3, "momentum": 0.9, "weight_decay": 1e-4, "warmup_iters": 500,
                 "warmup_factor": 0.001, "lr_steps": [0.4, 0.8], "lr_gamma": 0.2, "max_iters": 50000,
                 "grad_clip_norm": 10.0, "val_every_iters": 5000, "checkpoint_every": 1000}
    return {**_COMMON, **sched, "model": model}


def row_by_key(key: str) -> TableRow:
    for r in ROWS:
        if r.key == key:
            return r
    raise ValueError(f"unknown table row {key!r} (one of {', '.join(ROW_KEYS)})")
