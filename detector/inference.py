"""Inference API: run trained Ellipse R-CNN weights on RGB images of any size.

>>> det = EllipseDetector.load()              # the shipped weights (DEFAULT_WEIGHTS)
>>> out = det.predict([image_rgb_uint8])      # one dict per image

Two kinds of model:

* **native scale** (``ModelConfig.image_size == 0``, the shipped default): each image is taken at
  a *working scale* at which its objects are about ``fruit_px`` across. The scale is chosen
  automatically by probe passes (:mod:`detector.scale_choice`), or set by the caller
  (``scale``, or ``fruit_px``: the objects' typical diameter in the input image's pixels). At the
  working scale an image larger than ``tile_size`` is cut into overlapping tiles
  (:mod:`detector.tiling`), run a batch of tiles at a time (bounded memory; upscaled tiles are
  warped straight from the input, never the whole upscaled image), and the tiles' detections are
  merged into one per object.
* **fixed size** (``image_size > 0``, the first 128 px models): the image is resized so its
  longer side is ``image_size``.

Every prediction is mapped back to the input image exactly, with the inverse of the
resize/tile map (:func:`detector.augment.resize_affine`; the ellipse through its dual conic),
so every output is in the caller's pixels (OpenCV convention).
"""
from __future__ import annotations

import copy
from pathlib import Path

import cv2
import numpy as np
import torch

from .augment import compose_affine, invert_affine, output_size, resize_affine, shift_affine, transform_ellipses
from .dataset import image_to_tensor
from .flip_tta import fuse_flip_pair, mirror_detections
from .inference_speed import prepare_for_inference
from .pixel_refinement import applies_at, refine_with_pixels
from .scale_choice import Probe, choose_working_scale, probe_scales, probe_settles
from .tiling import cut_by_inner_edge, merge_detections, tile_grid
from .weights_io import build_model_from_weights

#: at most this many tiles per probe pass (those nearest the image centre)
MAX_PROBE_TILES = 4

DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "fruit.safetensors"


def resolve_device(device: str | torch.device | None) -> torch.device:
    """``None`` -> CUDA when available, else CPU."""
    if device is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def _check_image(img, k: int) -> np.ndarray:
    if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        desc = f"{type(img).__name__} {getattr(img, 'dtype', '')} {getattr(img, 'shape', '')}"
        raise ValueError(f"images[{k}]: expected an (H, W, 3) uint8 RGB array, got {desc}")
    return img


def _map_back(pred: dict, a_back: np.ndarray, score_thresh: float | None) -> dict:
    scores = pred["scores"].detach().float().cpu().numpy().astype(float)
    keep = np.ones(len(scores), bool) if score_thresh is None else scores >= score_thresh
    ellipses = pred["ellipses"].detach().float().cpu().numpy().astype(float)[keep]
    boxes = pred["boxes"].detach().float().cpu().numpy().astype(float)[keep]
    sx, sy = a_back[0, 0], a_back[1, 1]
    ell = transform_ellipses(ellipses, a_back) if len(ellipses) else np.zeros((0, 5))
    vis = boxes.copy()
    vis[:, [0, 2]] = boxes[:, [0, 2]] * sx + a_back[0, 2]
    vis[:, [1, 3]] = boxes[:, [1, 3]] * sy + a_back[1, 2]
    sig = pred.get("sigmas")
    if sig is not None:
        # centre sigmas scale per axis; axis sigmas by the mean scale (sx == sy up to rounding)
        sig = (sig.detach().float().cpu().numpy().astype(float)[keep]
               * np.array([sx, sy, np.sqrt(sx * sy), np.sqrt(sx * sy), 1.0]))
    out = {"ellipses": ell, "scores": scores[keep], "visible_boxes": vis, "sigmas": sig}
    if "head_ellipses" in pred:  # a refined model: the ellipse head's own ellipses (detector.ellipse_refinement)
        head = pred["head_ellipses"].detach().float().cpu().numpy().astype(float)[keep]
        out["head_ellipses"] = transform_ellipses(head, a_back) if len(head) else np.zeros((0, 5))
    return out


class EllipseDetector:
    """A loaded Ellipse R-CNN in eval mode."""

    def __init__(self, model: torch.nn.Module, config, device: torch.device, metadata: dict | None = None,
                 weights_path: Path | None = None, optimize: bool = False):
        """``optimize``: run a copy of ``model`` rewritten for speed (:mod:`detector.inference_speed`;
        same outputs to float32 rounding); ``self.model`` stays as given either way."""
        self.model = model.eval()
        self._runner = prepare_for_inference(copy.deepcopy(self.model)) if optimize else self.model
        self.config = config
        self.device = device
        self.metadata = metadata or {}
        self.weights_path = weights_path

    @classmethod
    def load(cls, weights: str | Path | None = None, device: str | torch.device | None = None) -> "EllipseDetector":
        """Load ``weights`` (default :data:`DEFAULT_WEIGHTS`) and its JSON config; ``InputError`` when bad."""
        path = Path(weights) if weights is not None else DEFAULT_WEIGHTS
        dev = resolve_device(device)
        model, config, meta = build_model_from_weights(path, dev)
        return cls(model, config, dev, meta, path, optimize=True)

    @property
    def native_scale(self) -> bool:
        return int(self.config.image_size) <= 0

    @property
    def target_fruit_px(self) -> float:
        """The object diameter (px, at the model input) inference brings objects to: the config's
        ``target_fruit_px``, or its ``fruit_px`` where that is unset."""
        t = self.config.target_fruit_px
        return float(self.config.fruit_px if t is None else t)

    @torch.no_grad()
    def predict(self, images: list[np.ndarray], batch_size: int = 8, score_thresh: float | None = None,
                scale: float | None = None, fruit_px: float | None = None, flip: bool = False) -> list[dict]:
        """Detect objects in each ``(H, W, 3)`` uint8 RGB image.

        Returns per image a dict: ``ellipses`` (N, 5) whole objects, ``scores`` (N,),
        ``visible_boxes`` (N, 4) ``[x0, y0, x1, y1]``, ``sigmas`` (N, 5) 1-sigma of the
        ellipse parameters or None (model without the uncertainty head), all in pixels of
        the input image, highest score first, and ``scale``, the working scale used.
        ``score_thresh`` filters on top of the model's own ``score_thresh``.

        Native-scale models only: ``scale`` fixes the working scale (input px -> model px);
        ``fruit_px`` gives the objects' typical diameter in input pixels instead (scale =
        :attr:`target_fruit_px` ``/ fruit_px``); neither: chosen automatically per image.

        ``flip``: horizontal-flip test-time augmentation (:mod:`detector.flip_tta`): each image is
        also detected mirrored, at the working scale chosen for it, and the two passes are fused;
        twice the time.

        A model with a pixel refiner (:mod:`detector.pixel_refinement`) then refines the ellipses of
        each image detected at a working scale of at most ``MAX_WORKING_SCALE`` from crops of the image.
        """
        if isinstance(images, np.ndarray) and images.ndim == 3:
            images = [images]
        images = [_check_image(im, k) for k, im in enumerate(images)]
        batch_size = max(1, int(batch_size))
        if not self.native_scale:
            raw = self._predict_resized(images, batch_size)
        else:
            if fruit_px is not None:
                scale = self.target_fruit_px / float(fruit_px)
            raw = self._predict_native(images, batch_size, scale)
        if flip:
            raw = self._fuse_mirrored(images, raw, batch_size)
        raw = [(self._refine_from_pixels(im, d, s), s) for im, (d, s) in zip(images, raw)]
        out = []
        for d, s in raw:
            keep = np.ones(len(d["scores"]), bool) if score_thresh is None else d["scores"] >= score_thresh
            order = np.argsort(-d["scores"][keep], kind="stable")
            res = {k: (None if v is None else v[keep][order]) for k, v in d.items() if k != "head_ellipses"}
            res["scale"] = s
            out.append(res)
        return out

    def _refine_from_pixels(self, image: np.ndarray, d: dict, scale: float) -> dict:
        """``d`` with its ellipses refined from ``image``'s own pixels (:mod:`detector.pixel_refinement`)
        where the model has a pixel refiner and ``scale`` is one it runs at; else ``d`` itself."""
        head = getattr(self.model, "pixel_refiner", None)
        if head is None or not applies_at(float(scale)) or not len(d["ellipses"]):
            return d
        return {**d, "ellipses": refine_with_pixels(head, image, d["ellipses"])}

    def _fuse_mirrored(self, images: list[np.ndarray], raw: list[tuple[dict, float]],
                       batch_size: int) -> list[tuple[dict, float]]:
        """Detect the mirror image of each image at its working scale (images of one scale batched
        together) and fuse each with the image's own detections ``raw``."""
        mirrored: list[dict | None] = [None] * len(images)
        by_scale: dict[float, list[int]] = {}
        for k, (_, s) in enumerate(raw):
            by_scale.setdefault(float(s), []).append(k)
        for s, idx in by_scale.items():
            mirror = [np.ascontiguousarray(images[k][:, ::-1]) for k in idx]
            res = (self._predict_native(mirror, batch_size, s) if self.native_scale
                   else self._predict_resized(mirror, batch_size))
            for k, (d, _) in zip(idx, res):
                mirrored[k] = mirror_detections(d, images[k].shape[1])
        return [(fuse_flip_pair(d, m), s) for (d, s), m in zip(raw, mirrored)]

    # ------------------------------------------------------------------ fixed-size models
    def _predict_resized(self, images: list[np.ndarray], batch_size: int) -> list[tuple[dict, float]]:
        out = []
        size = self.config.image_size
        for start in range(0, len(images), batch_size):
            chunk = images[start:start + batch_size]
            tensors, backs, scales = [], [], []
            for im in chunk:
                h, w = im.shape[:2]
                dw, dh = output_size(w, h, size)
                if (dw, dh) != (w, h):
                    interp = cv2.INTER_AREA if dw < w else cv2.INTER_LINEAR
                    im = cv2.resize(im, (dw, dh), interpolation=interp)
                tensors.append(image_to_tensor(im).to(self.device))
                backs.append(invert_affine(resize_affine(w, h, dw, dh)))
                scales.append(dw / w)
            for pred, back, s in zip(self._runner(tensors), backs, scales):
                out.append((_map_back(pred, back, None), s))
        return out

    # ------------------------------------------------------------------ native-scale models
    def _tile_jobs(self, image: np.ndarray, scale: float, max_tiles: int | None = None) -> tuple[list, bool]:
        """The tiles of ``image`` at ``scale``: ``([(crop, a_back, tile, (sw, sh))], covers whole image)``."""
        h, w = image.shape[:2]
        sw, sh = max(1, int(round(w * scale))), max(1, int(round(h * scale)))
        tiles = tile_grid(sw, sh, int(self.config.tile_size), int(self.config.tile_overlap))
        whole = True
        if max_tiles is not None and len(tiles) > max_tiles:
            center = np.array([sw / 2.0, sh / 2.0])
            dist = [np.linalg.norm(np.array([(t[0] + t[2]) / 2.0, (t[1] + t[3]) / 2.0]) - center) for t in tiles]
            tiles = [tiles[i] for i in np.argsort(dist, kind="stable")[:max_tiles]]
            whole = False
        resize = resize_affine(w, h, sw, sh)
        scaled = None
        if scale <= 1.0 and (sw, sh) != (w, h):  # downscale once with area averaging (no aliasing)
            scaled = cv2.resize(image, (sw, sh), interpolation=cv2.INTER_AREA)
        elif (sw, sh) == (w, h):
            scaled = image
        jobs = []
        for t in tiles:
            x0, y0, x1, y1 = t
            a = compose_affine(resize, shift_affine(-x0, -y0))
            if scaled is not None:
                crop = scaled[y0:y1, x0:x1]
            else:  # upscaled: warp just this tile from the input
                crop = cv2.warpAffine(image, a, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR,
                                      borderMode=cv2.BORDER_REPLICATE)
            jobs.append((crop, invert_affine(a), t, (sw, sh)))
        return jobs, whole

    def _run_jobs(self, jobs: list, batch_size: int) -> list[dict]:
        """Run the model on every job's crop; detections in input pixels. A batch holds crops of one
        size only: the model pads a batch to its largest image, so a small probe batched with a
        full tile would cost a full tile."""
        by_shape: dict[tuple[int, int], list[int]] = {}
        for j, job in enumerate(jobs):
            by_shape.setdefault(tuple(job[0].shape[:2]), []).append(j)
        batches = [idx[i:i + batch_size] for idx in by_shape.values() for i in range(0, len(idx), batch_size)]
        results: list[dict | None] = [None] * len(jobs)
        for idx in batches:
            tensors = [image_to_tensor(jobs[j][0]).to(self.device) for j in idx]
            for j, pred in zip(idx, self._runner(tensors)):
                _, back, tile, (sw, sh) = jobs[j]
                d = _map_back(pred, back, None)
                x0, y0 = tile[0], tile[1]
                boxes_scaled = pred["boxes"].detach().float().cpu().numpy().astype(float) + [x0, y0, x0, y0]
                d["cut"] = cut_by_inner_edge(boxes_scaled, tile, sw, sh)
                results[j] = d
        return results

    def _detect_tile_groups(self, groups: list[list], batch_size: int,
                            known: list[dict] | None = None) -> tuple[list[dict], list[dict]]:
        """Run every group's tiles (all groups batched together) and merge each group's detections
        into one per object (:func:`detector.tiling.merge_detections`). Returns one dict per group,
        and per group its tiles' own detections keyed by tile ``(x0, y0, x1, y1)``. ``known[g]``:
        detections of group ``g``'s tiles already run at the same scale (a probe's), used as they are."""
        known = known or [{} for _ in groups]
        todo = [[job for job in g if job[2] not in kn] for g, kn in zip(groups, known)]
        results = self._run_jobs([job for g in todo for job in g], batch_size)
        merged, per_tile, start = [], [], 0
        for g, t, kn in zip(groups, todo, known):
            fresh = dict(zip([job[2] for job in t], results[start:start + len(t)]))
            start += len(t)
            part = [kn[job[2]] if job[2] in kn else fresh[job[2]] for job in g]
            merged.append(merge_detections(part, [r["cut"] for r in part]))
            per_tile.append({job[2]: r for job, r in zip(g, part)})
        return merged, per_tile

    def _run_probes(self, images: list[np.ndarray], jobs: list[tuple[int, float]], batch_size: int,
                    probes: list[list[Probe]], merged: dict[tuple[int, float], dict],
                    tiles_run: dict[tuple[int, float], dict]) -> None:
        """Probe passes ``(image index, scale)``, batched together; appends each :class:`Probe` to
        ``probes[k]``, keeps its detections in ``merged[(k, scale)]`` and its tiles' own in
        ``tiles_run[(k, scale)]`` (a final pass at the same scale runs only the other tiles)."""
        groups, meta = [], []
        for k, s in jobs:
            tiles, whole = self._tile_jobs(images[k], s, MAX_PROBE_TILES)
            groups.append(tiles)
            meta.append((k, s, whole))
        for (k, s, whole), d, per_tile in zip(meta, *self._detect_tile_groups(groups, batch_size)):
            e = d.get("head_ellipses", d["ellipses"])  # the scale is chosen as without a refiner
            diam = 2.0 * np.sqrt(e[:, 2] * e[:, 3]) if len(e) else np.zeros(0)
            probes[k].append(Probe(s, whole, diam, d["scores"]))
            merged[(k, s)] = d
            tiles_run[(k, s)] = per_tile

    def _predict_native(self, images: list[np.ndarray], batch_size: int,
                        scale: float | None) -> list[tuple[dict, float]]:
        fruit_px, target = float(self.config.fruit_px), self.target_fruit_px
        scales: list[float] = [float(scale)] * len(images) if scale is not None else [1.0] * len(images)
        final: list[dict | None] = [None] * len(images)
        tiles_run: dict[tuple[int, float], dict] = {}  # (image, scale) -> the probe's tiles' detections
        if scale is None:
            probes: list[list[Probe]] = [[] for _ in images]
            pending = list(range(len(images)))
            merged: dict[tuple[int, float], dict] = {}
            for upscale in (False, True):
                ladders = {k: probe_scales(images[k].shape[1], images[k].shape[0], upscale) for k in pending}
                self._run_probes(images, [(k, ladders[k][0]) for k in pending], batch_size, probes, merged,
                                 tiles_run)
                # the rest of the ladder only where the first probe is not already the answer
                rest = [k for k in pending if len(ladders[k]) > 1 and not probe_settles(probes[k][0], fruit_px, target)]
                self._run_probes(images, [(k, s) for k in rest for s in ladders[k][1:]], batch_size, probes, merged,
                                 tiles_run)
                for k in pending:
                    scales[k], reuse = choose_working_scale(probes[k], fruit_px, target)
                    final[k] = None if reuse is None else merged[(k, reuse.scale)]
                # second round (3x) only for images where nothing was found
                pending = [k for k in pending if all(p.support(fruit_px) <= 0 for p in probes[k])]
                if not pending:
                    break
        todo = [k for k in range(len(images)) if final[k] is None]
        groups = [self._tile_jobs(images[k], scales[k])[0] for k in todo]
        # a probe at the working scale that covered only some tiles: those are not run again
        known = [tiles_run.get((k, scales[k]), {}) for k in todo]
        for k, d in zip(todo, self._detect_tile_groups(groups, batch_size, known)[0]):
            final[k] = d
        return [(d, s) for d, s in zip(final, scales)]
