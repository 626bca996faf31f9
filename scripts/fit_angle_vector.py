"""Fit the doubled-angle readout (detector.angle_vector) of an Ellipse R-CNN on its frozen features.

    .venv/bin/python scripts/fit_angle_vector.py --weights detector/weights/fruit.safetensors \
        --train-set data/fruit/train/annotations.json --train-set data/fruit_dr/train/annotations.json \
        --out runs/angle_vector/fruit.safetensors [--ridge 10] [--max-images N] [--min-visibility 0.3] \
        [--eval-set data/val3d_512/scenes3d_3view/annotations.json ...]

Every image of each training set is scaled so that its median object is the model's ``fruit_px``
across (the scale the detector's own choice aims at), its GT visible boxes are the proposals, and the
model's f_e is read on each (:func:`detector.angle_vector.ellipse_features_on_boxes`). Objects less
than ``--min-visibility`` visible and those without an angle (circles, box-only) are left out. The
readout ``v = W f_e + c`` is the closed-form weighted ridge fit (:func:`fit_angle_vector`). The output
is the input model with ``angle_vector_head`` on and the fitted readout; every other tensor and the
rest of its config (score calibration, inference settings) are kept, so only the angle of its
detections changes. A model that has a readout already gets it refitted (f_e does not depend on it).
Use training sets only: the validation and test splits judge the result. ``--eval-set`` prints, for
each validation set, the 2D angle error (deg) of its elongated objects (GT ``a / b >= 1.15``) with the
model's own angle (``pi delta_Theta``) and with the fitted readout, on the same proposals.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from detector.angle_vector import ellipse_features_on_boxes, fit_angle_vector  # noqa: E402
from detector.dataset import image_to_tensor, read_ellipse_coco  # noqa: E402
from detector.image_io import read_image_rgb  # noqa: E402
from detector.mixed_data import object_diameters  # noqa: E402
from detector.weights_io import build_model_from_weights, load_weights, save_weights  # noqa: E402
from quadric_slam.ellipse import abs_angle_difference  # noqa: E402
from quadric_slam.errors import InputError, run_command  # noqa: E402
from quadric_slam.scene_io import file_sha256  # noqa: E402

HEAD = "roi_heads.ellipse_head.angle_vector"
# the evaluation's population: objects whose GT ellipse is at least this elongated
ELONGATED_RATIO = 1.15


def set_features(model: torch.nn.Module, annotations: str, fruit_px: float, min_visibility: float,
                 max_images: int | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """f_e (N, R), the GT ellipses (N, 5) in the scaled image's pixels and the visible fractions (N,)
    (1 where not given) of one set's usable objects."""
    feats, ells, visible = [], [], []
    records = read_ellipse_coco(annotations, require_ellipse=False)
    for rec in records[:max_images]:
        vis = np.where(np.isfinite(rec.visibility), rec.visibility, 1.0) if len(rec.visibility) else rec.visibility
        use = rec.angle_known & (vis >= min_visibility) if len(rec.boxes) else np.zeros(0, bool)
        if not use.any():
            continue
        s = fruit_px / float(np.median(object_diameters(rec.boxes[use], rec.ellipses[use])))
        image = read_image_rgb(rec.path)
        h, w = image.shape[:2]
        size = (max(1, int(round(w * s))), max(1, int(round(h * s))))
        image = cv2.resize(image, size, interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
        boxes = torch.tensor(rec.boxes[use] * s, dtype=torch.float32)
        feats.append(ellipse_features_on_boxes(model, image_to_tensor(image), boxes).numpy())
        e = rec.ellipses[use].copy()
        e[:, :4] *= s
        ells.append(e)
        visible.append(vis[use])
    if not feats:
        raise InputError(annotations, None, None, "no object with an angle and enough visibility to fit on")
    return np.concatenate(feats), np.concatenate(ells), np.concatenate(visible)


def evaluation_rows(model: torch.nn.Module, w: np.ndarray, c: np.ndarray, path: str, fruit_px: float,
                    min_visibility: float, max_images: int | None) -> list[str]:
    """Lines comparing the model's own angle (pi delta_Theta) with the fitted readout's on one set's
    objects whose GT axis ratio is at least ELONGATED_RATIO (GT visible boxes as proposals)."""
    f, e, vis = set_features(model, path, fruit_px, min_visibility, max_images)
    with torch.no_grad():
        own = model.roi_heads.ellipse_head.offsets(torch.tensor(f, dtype=torch.float32))[:, 5].numpy() * np.pi
    v = f @ w.T + c
    elongated = e[:, 2] >= ELONGATED_RATIO * e[:, 3]
    lines = []
    fitted = 0.5 * np.arctan2(v[:, 1], v[:, 0])
    readouts = (("delta_Theta (the paper's offset)", own), ("doubled-angle readout", fitted))
    for label, theta in readouts:
        err = np.degrees(abs_angle_difference(theta, e[:, 4]))
        parts = [f"mean {err[elongated].mean():.1f}", f"median {np.median(err[elongated]):.1f}"]
        for name, m in (("visible < 0.6", vis < 0.6), ("visible >= 0.9", vis >= 0.9)):
            if (elongated & m).any():
                parts.append(f"{name}: mean {err[elongated & m].mean():.1f}")
        lines.append(f"{path}: {label}, {int(elongated.sum())} objects with a / b >= {ELONGATED_RATIO}: "
                     + ", ".join(parts) + " deg")
    return lines


def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(max(1, args.threads))
    weights = load_weights(args.weights)
    config = weights.config
    model, _, _ = build_model_from_weights(args.weights)
    model = model.float().eval()
    feats, ells = [], []
    for path in args.train_set:
        f, e, _ = set_features(model, path, float(config.fruit_px), args.min_visibility, args.max_images)
        print(f"{path}: {len(f)} objects", file=sys.stderr)
        feats.append(f)
        ells.append(e)
    w, c = fit_angle_vector(np.concatenate(feats), np.concatenate(ells), ridge=args.ridge)
    dtype = weights.state_dict["roi_heads.ellipse_head.offsets.weight"].dtype
    state = dict(weights.state_dict)
    state[HEAD + ".weight"] = torch.tensor(w, dtype=dtype)
    state[HEAD + ".bias"] = torch.tensor(c, dtype=dtype)
    new_config = dataclasses.replace(config, angle_vector_head=True)
    meta = {**weights.metadata, "angle_vector_fit": {
        "from": str(args.weights), "from_sha256": file_sha256(args.weights), "train_sets": list(args.train_set),
        "objects": int(sum(len(f) for f in feats)),
        "ridge": args.ridge, "min_visibility": args.min_visibility,
        "command": "python scripts/fit_angle_vector.py " + " ".join(sys.argv[1:])}}
    save_weights(args.out, state, new_config, meta)
    print(f"wrote {args.out} (angle readout fitted on {sum(len(f) for f in feats)} objects)")
    for path in args.eval_set or []:
        for line in evaluation_rows(model, w, c, path, float(config.fruit_px), args.min_visibility, args.max_images):
            print(line)
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--weights", required=True, help="an Ellipse R-CNN weights file (a readout it has is refitted)")
    p.add_argument("--train-set", action="append", required=True, help="COCO+ellipse annotations (repeatable)")
    p.add_argument("--out", required=True, help="the weights file to write (with its .json)")
    p.add_argument("--ridge", type=float, default=10.0, help="L2 weight of the ridge fit (default 10)")
    p.add_argument("--min-visibility", type=float, default=0.3, help="leave out objects less visible (default 0.3)")
    p.add_argument("--eval-set", action="append", default=None,
                   help="validation annotations to report the 2D angle error on, before and after (repeatable)")
    p.add_argument("--max-images", type=int, default=None, help="use at most this many images of each set")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    args = p.parse_args(argv)
    return run_command("fit_angle_vector", lambda: run(args), error_prefix="fit_angle_vector: error: ")


if __name__ == "__main__":
    raise SystemExit(main())
