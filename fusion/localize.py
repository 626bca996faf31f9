"""``localize``: locate ellipsoidal objects in 3D from posed images (DESIGN.md, "The commands users run").

::

    localize --views DIR --poses POSES.json [--detections DETS.json] [--weights FILE]
             [--gt GT.json] [--out DIR] [--rrd FILE] [--spawn | --serve]
             [--refine-poses] [--min-views N] [--unexplained-misses N] [--two-view-size-ratio R] [--no-sigma]

Reads the scene folder (images + poses.json; without ``--detections`` the
shipped Ellipse R-CNN weights, or ``--weights``, detect the objects), associates
the detections across views, initialises each object in closed form and
refines all of them with GTSAM. Writes to ``--out`` (default ``localize_out/``):

- ``detections.json``: the detections used (``ellipsoids.json`` refers into it);
- ``ellipsoids.json``: per object ``id, center, radii, rotation, views,
  detections ([image, index] pairs), reprojection_rms_px, covariance``, plus an
  ``unlocalized`` list (detections that gave no object, with the reason) and,
  with ``--refine-poses``, ``camera_to_world`` per view;
- ``report.md`` (always): the fruit found, a summary paragraph and a table, and with ``--gt``
  the errors against ground truth (:mod:`fusion.report`, also as ``report.json``);
- ``fruit.csv`` (always): one row per fruit (:mod:`fusion.fruit_table` documents every column)
  and ``fruit_sizes.png``, a histogram of the sizes;
- ``ellipsoids.ply`` (one mesh, a colour per object);
- ``recording.rrd`` (or ``--rrd FILE``): the Rerun recording; ``--spawn`` also
  opens the native viewer, ``--serve`` serves the web viewer on 127.0.0.1 only
  (free ports; the URL is printed) until interrupted (:mod:`fusion.viewer`).

Exit status: 0 done (also when little could be localized: a warning, and the
reasons in ``unlocalized``), 2 bad input (a one-line message naming the file,
entry and field; nothing is written: every input is validated before any
output, and every output is written to a temporary file and renamed), 1 a
fault of its own.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

from detector.flip_tta import CLI_HELP as FLIP_TTA_HELP
from quadric_slam.camera import Camera
from quadric_slam.errors import InputError, check_output_dir, check_output_file, positive_float, run_command
from quadric_slam.scene_io import (
    Detection,
    atomic_write_json,
    atomic_write_text,
    check_detections_match_poses,
    file_sha256,
    image_path,
    load_detections,
    load_ellipsoids,
    load_poses,
    poses_are_scale_free,
    save_detections,
)

from .negative_evidence import MIN_UNEXPLAINED_MISSES
from .size_consistency import MAX_TWO_VIEW_SIZE_RATIO
from .seed_score import SEED_MIN_SCORE
from .viewer import check_viewer, open_viewer

DEFAULT_OUT = "localize_out"
PROG = "localize"


def score_fraction(text: str) -> float:
    """argparse type: a score threshold in [0, 1]."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {text!r}") from None
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="Locate ellipsoidal objects in 3D from posed images "
                                "(Ellipse R-CNN detections fused through dual quadrics).")
    p.add_argument("--views", required=True, help="folder holding the images named in the poses file")
    p.add_argument("--poses", required=True, help="poses.json (native), a nerfstudio transforms.json, or a COLMAP "
                   "sparse model folder (text or binary, e.g. sparse/0); distorted cameras are undistorted first")
    p.add_argument("--detections", help="detections.json to use instead of running the detector")
    p.add_argument("--weights", help="Ellipse R-CNN weights (.safetensors) instead of the shipped ones")
    size = p.add_mutually_exclusive_group()
    size.add_argument("--scale", type=positive_float, default=None,
                      help="detector working scale (model px per image px); "
                           "default: chosen per image from probe passes")
    size.add_argument("--fruit-px", type=positive_float, default=None,
                      help="typical fruit diameter in the images (px); sets the working scale instead of --scale")
    p.add_argument("--flip-tta", action=argparse.BooleanOptionalAction, default=None,
                   help=FLIP_TTA_HELP + ("; on by default here (--no-flip-tta: one pass, half the detector's time)"
                                         if DEFAULT_FLIP_TTA else ""))
    p.add_argument("--score-thresh", type=score_fraction, default=None,
                   help=f"use detections scoring at least this (default {DEFAULT_SCORE_THRESH} for the detector's own; "
                        "with --detections, all unless given; detections without a score are kept)")
    units = p.add_mutually_exclusive_group()
    units.add_argument("--known-distance", nargs=3, metavar=("IMAGE_A", "IMAGE_B", "METRES"),
                       help="scale-free poses (COLMAP): the distance between the camera centres of two views, "
                       "in metres; every output is then in metres")
    units.add_argument("--fruit-diameter", type=positive_float, metavar="METRES",
                       help="scale-free poses (COLMAP): the median fruit diameter in metres; the poses are scaled "
                       "so that the localized fruit have it (a size prior, so sizes then carry no information)")
    p.add_argument("--gt",
                   help="gt.json: ground truth; adds the errors to report.md and fruit.csv and writes report.json")
    p.add_argument("--out", default=DEFAULT_OUT, help=f"output folder (default {DEFAULT_OUT}/)")
    p.add_argument("--rrd", help="Rerun recording to write (default OUT/recording.rrd)")
    viewer = p.add_mutually_exclusive_group()
    viewer.add_argument("--spawn", action="store_true", help="also open the native Rerun viewer on the recording "
                        "(needs a display, DISPLAY or WAYLAND_DISPLAY: checked before any work)")
    viewer.add_argument("--serve", action="store_true", help="also serve the Rerun web viewer on 127.0.0.1 only, "
                        "on free ports; prints the URL; Ctrl-C ends")
    p.add_argument("--refine-poses", action="store_true",
                   help="refine the camera poses too (priors at the input poses)")
    p.add_argument("--min-views", type=int, default=2,
                   help="objects seen in fewer views are not localized (default 2, at least 2)")
    p.add_argument("--unexplained-misses", type=int, default=MIN_UNEXPLAINED_MISSES, metavar="N",
                   help="drop a two-view object that projects into N or more other views with no detection "
                        "covering its place (a detection of an object wholly behind it does not count; likely two "
                        f"false detections; default {MIN_UNEXPLAINED_MISSES}, 0: never; fusion/negative_evidence.py)")
    p.add_argument("--two-view-size-ratio", type=float, default=MAX_TWO_VIEW_SIZE_RATIO, metavar="R",
                   help="drop a two-view object whose mean radius exceeds R x the median of the objects seen in 3 or "
                        "more views and that does not fit its two detections exactly (likely detections of two "
                        "different fruit; assumes fruit of one size per scene; "
                        f"default {MAX_TWO_VIEW_SIZE_RATIO:g}, 0: never; fusion/size_consistency.py)")
    p.add_argument("--seed-min-score", type=score_fraction, default=SEED_MIN_SCORE, metavar="SCORE",
                   help="detections scoring below this are weak: they may join an object but never found one with "
                        f"another weak one (default {SEED_MIN_SCORE}, chosen on validation scenes for the shipped "
                        "detector; fusion/seed_score.py)")
    p.add_argument("--no-sigma", action="store_true",
                   help="ignore the detections' sigma (1 px for every ellipse parameter)")
    from .shape_prior_option import DEFAULT_SHAPE_PRIOR, SHAPE_PRIOR_MODES, shape_prior_arg

    p.add_argument("--shape-prior", type=shape_prior_arg, default=DEFAULT_SHAPE_PRIOR, metavar="PRIOR",
                   help="weak prior on each object's log-radii, for objects the views leave ill-posed "
                        "(narrow baseline, two views): 'fruit' (default: 4 cm, size sigma 0.7, shape sigma 0.3, "
                        "plausible up to 3:1), "
                        "'off', a radius in metres, or key=value pairs over the fruit default "
                        "(radius, size_sigma, shape_sigma, max_aspect), e.g. 'radius=0.05,max_aspect=2'")
    p.add_argument("--shape-prior-mode", choices=SHAPE_PRIOR_MODES, default="auto",
                   help="'auto' (default): the prior only on two-view objects and on objects whose free solution is "
                        "implausible; 'always': on every object (a small bias where the views fix the shape)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    return p


# ----------------------------------------------------------------------------- input validation (no writes)


def read_images(views_dir: Path, cameras: dict[str, Camera], poses_file: str) -> dict[str, np.ndarray]:
    """Decode every view's image (RGB uint8), check its size against the poses (InputError otherwise) and
    undistort it when its camera has lens distortion (the pipeline works on the pinhole image). An image
    whose real path (links resolved) leaves the views folder is refused."""
    from detector.image_io import read_image_rgb, undistort_image

    root = views_dir.resolve()
    images = {}
    for i, (name, cam) in enumerate(cameras.items()):
        path = image_path(views_dir, name)
        if not path.is_file():
            raise InputError(poses_file, f"views[{i}]", "image", f"{name!r} does not exist in {views_dir}")
        if not path.resolve().is_relative_to(root):
            raise InputError(poses_file, f"views[{i}]", "image", f"{name!r} links to {str(path.resolve())!r}, "
                             f"outside the views folder {str(views_dir)!r}")
        img = read_image_rgb(path)
        h, w = img.shape[:2]
        if (w, h) != (cam.width, cam.height):
            raise InputError(poses_file, f"views[{i}]", "width/height",
                             f"{name!r} is {w}x{h} pixels, the poses say {cam.width}x{cam.height}")
        images[name] = undistort_image(img, cam)
    return images


def check_object_ids(detections: dict[str, list[Detection]], file: str) -> None:
    """A known object may appear at most once per view."""
    for i, (name, dets) in enumerate(detections.items()):
        seen: dict[int, int] = {}
        for j, d in enumerate(dets):
            if d.object_id is None:
                continue
            if d.object_id < 0:
                raise InputError(file, f"views[{i}].detections[{j}]", "object_id", f"must be >= 0, got {d.object_id}")
            if d.object_id in seen:
                raise InputError(file, f"views[{i}].detections[{j}]", "object_id",
                                 f"object {d.object_id} appears twice in {name!r} "
                                 f"(also detections[{seen[d.object_id]}])")
            seen[d.object_id] = j


def check_out_dir(out: Path, rrd: Path) -> None:
    """``--out`` a writable folder (or one that can be made) and ``--rrd`` a writable file, directly in
    ``--out`` when inside it: checked before any work."""
    check_output_dir(out, "--out", beside=True)  # the staging folder sits beside --out
    rel = _inside(rrd, out)
    check_output_file(str(rrd), "--rrd", folder_checked=rel is not None)  # directly in --out: staged with it
    if rel is None and Path(os.path.abspath(rrd)).is_relative_to(os.path.abspath(out)):
        raise InputError(str(rrd), None, None, "--rrd inside --out must be directly in it (or outside it)")


def _inside(path: Path, folder: Path) -> str | None:
    """``path``'s name when it lies directly in ``folder``, else None."""
    p = Path(os.path.abspath(path))
    return p.name if p.parent == Path(os.path.abspath(folder)) else None


#: detections of the shipped detector below this score are not fused. Chosen on the validation scenes
#: (data/val3d_128 and data/val3d_512, 12 settings x 3 views each, seed 7; results/val3d/score_thresh/README.md):
#: from 0.3 down to 0.1 both the soup and stage 3 find more of the fruit with no more false objects, since a
#: weak detection (under AssociationConfig.seed_min_score) joins an object but never founds one with another
#: weak one; 0.05 is as good there, 0.1 keeps a margin against the clutter of real photos.
DEFAULT_SCORE_THRESH = 0.1

#: localize detects each view also mirrored (horizontal-flip test-time augmentation, :mod:`detector.flip_tta`)
#: unless told ``--no-flip-tta``. Chosen on the validation scenes (results/flip_tta/README.md, seventeenth
#: session): with the shipped detector and the three-view pruning it finds more of the fruit seen in all views
#: on four of five sets (96.7 -> 98.3, 97.4 -> 96.9, 82.4 -> 86.3, 92.8 -> 95.6 and 74.5 -> 78.4 %) and takes
#: the long axis at 512 px from 12.7 / 11.7 / 22.9 to 11.9 / 11.5 / 22.5 deg, for twice the detector's time.
#: ``python -m detector detect`` keeps one pass (its 640x480 speed goal; the F1 of real photos at the
#: calibrated threshold does not move with it).
DEFAULT_FLIP_TTA = True


def detect_images(detector, images: dict[str, np.ndarray], progress: bool = False, scale: float | None = None,
                  fruit_px: float | None = None, score_thresh: float | None = DEFAULT_SCORE_THRESH,
                  flip: bool = DEFAULT_FLIP_TTA) -> dict[str, list[Detection]]:
    """Run a loaded ``EllipseDetector`` on every image, one ``predict`` call per image; ``scale`` /
    ``fruit_px`` set the working scale (native-scale models; default: automatic per image);
    detections scoring below ``score_thresh`` are dropped (None: the model's own threshold);
    ``flip``: horizontal-flip test-time augmentation (:mod:`detector.flip_tta`)."""
    from tqdm import tqdm

    from detector.records import prediction_to_detections

    return {name: prediction_to_detections(detector.predict([images[name]], scale=scale, fruit_px=fruit_px,
                                                            score_thresh=score_thresh, flip=flip)[0])
            for name in tqdm(list(images), desc="detecting", unit="image", file=sys.stderr, disable=not progress)}


def run_detector(weights: str | None, images: dict[str, np.ndarray], progress: bool, scale: float | None = None,
                 fruit_px: float | None = None, score_thresh: float | None = DEFAULT_SCORE_THRESH,
                 flip: bool = DEFAULT_FLIP_TTA) -> dict[str, list[Detection]]:
    """Ellipse R-CNN on every image (imported here so fusion works without torch loaded)."""
    from detector.inference import EllipseDetector

    return detect_images(EllipseDetector.load(weights), images, progress, scale, fruit_px, score_thresh, flip)


# ----------------------------------------------------------------------------- outputs


def ellipsoids_document(result, refine_poses: bool, units: str = "m", detections_sha256: str | None = None) -> dict:
    """The ellipsoids.json object (DESIGN.md format plus ``unlocalized`` and, with --refine-poses, camera poses);
    ``units`` is ``"m"``, or ``"model"`` for scale-free poses given no scale (lengths in the poses' units);
    ``detections_sha256``: the SHA-256 of the detections.json its ``[image, index]`` references point into."""
    items = []
    for o in result.objects:
        e = o.ellipsoid
        item = {"id": int(o.id), "center": e.center, "radii": e.radii, "rotation": e.rotation, "views": o.views,
                "detections": [[n, int(k)] for n, k in o.detections],
                "reprojection_rms_px": float(o.reprojection_rms_px)}
        if o.covariance is not None:
            item["covariance"] = np.asarray(o.covariance, float)
        items.append(item)
    doc = {"units": units, **({"detections_sha256": detections_sha256} if detections_sha256 else {}),
           "ellipsoids": items,
           "unlocalized": [{"detections": [[n, int(k)] for n, k in u.detections], "reason": u.reason}
                           for u in result.unlocalized]}
    if refine_poses:
        doc["camera_to_world"] = {n: np.asarray(m, float) for n, m in result.camera_to_world.items()}
    return doc


def _gt_labels(report: dict) -> tuple[dict[int, str], dict[int, str]]:
    est, gt = {}, {}
    for r in report["objects"]:
        rot = "n/a" if r["rotation_error_deg"] is None else f"{r['rotation_error_deg']:.2f} deg"
        est[r["id"]] = f"#{r['id']}: {r['position_error_cm']:.2f} cm, {r['size_error_percent']:.1f} %, {rot}"
        gt[r["gt_id"]] = f"GT {r['gt_id']}"
    return est, gt


def recording_markdown(report_text: str) -> str:
    """``report.md``'s text for the recording's fruit table: without the image link (the plot is a file beside it)."""
    return "\n".join(ln for ln in report_text.splitlines() if not ln.startswith("![")) + "\n"


def recording_inputs(cameras, images, detections, result, gt_records, report, report_text: str) -> dict:
    """:func:`write_recording`'s arguments for a run: cameras (with the refined poses), images, each view's
    ellipses and scores as arrays, the estimates and the ground truth (cheap to send to an output worker)."""
    _, gt_labels = _gt_labels(report) if report else ({}, {})
    gt = gt_records or []
    return {
        "cameras": {n: Camera(c.K, c.width, c.height, result.camera_to_world.get(n, c.camera_to_world))
                    for n, c in cameras.items()},
        "images": images,
        "detections": {n: (np.array([d.ellipse for d in ds]).reshape(-1, 5), [d.score for d in ds])
                       for n, ds in detections.items()},
        "estimates": [o.ellipsoid for o in result.objects], "estimate_ids": [o.id for o in result.objects],
        "object_detections": {o.id: o.detections for o in result.objects},
        "ground_truth": [r.ellipsoid for r in gt], "ground_truth_ids": [r.id for r in gt],
        "ground_truth_labels": [gt_labels.get(r.id, f"GT {r.id}") for r in gt] if gt_records else None,
        "report_markdown": recording_markdown(report_text),
    }


def write_recording(path: Path, cameras, images, detections, estimates, estimate_ids, object_detections,
                    ground_truth, ground_truth_ids, ground_truth_labels, report_markdown: str) -> None:
    """The Rerun recording (:mod:`quadric_slam.rerun_log`) saved to ``path``, a file of the staged output set
    (:mod:`fusion.output_set` moves it into place with the rest, or removes it on failure). The arguments are
    :func:`recording_inputs`'s.

    2D ellipses take their object's colour (grey: no object), the fruit table is logged as markdown;
    ``--spawn`` / ``--serve`` open the finished file afterwards (:mod:`fusion.viewer`).
    """
    from quadric_slam import rerun_log

    names = list(cameras)
    if estimates:
        target = np.mean([e.center for e in estimates], axis=0)
    else:
        from quadric_slam.camera import triangulate_rays  # where the optical axes meet

        target = triangulate_rays(np.stack([c.center for c in cameras.values()]),
                                  np.stack([c.camera_to_world[:3, 2] for c in cameras.values()]), ridge=1e-12)
    bp = rerun_log.default_blueprint(names, rerun_log.framing_eye(list(cameras.values()), target), report=True)
    rec = rerun_log.new_recording()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    rec.save(str(path), default_blueprint=bp)
    ids = rerun_log.detection_object_ids({n: len(e) for n, (e, _) in detections.items()}, object_detections)
    try:
        rerun_log.log_scene(
            rec, cameras, images, detections,
            estimates=estimates, estimate_ids=estimate_ids,
            ground_truth=ground_truth, ground_truth_ids=ground_truth_ids,
            ground_truth_labels=ground_truth_labels,
            detection_ids=ids, report_markdown=report_markdown,
        )
        rec.flush()
    finally:
        rec.disconnect()


UNITS_WARNING = ("The poses have no metric scale (a COLMAP model): lengths are in the model's units, not metres "
                 "(give --known-distance or --fruit-diameter).")


def _rescale_to_fruit_diameter(result, cameras, diameter_m: float, fuse):
    """``--fruit-diameter``: scale the cameras so that the median localized fruit of ``result`` is
    ``diameter_m`` across and fuse again (``fuse(cameras) -> result``) in metres. Returns
    ``(result, cameras, metric)``; without any fruit the scale stays unknown."""
    from .metric_scale import fruit_diameter_scale, scale_cameras

    s = fruit_diameter_scale([o.ellipsoid.radii for o in result.objects], diameter_m)
    if s is None:
        print(f"{PROG}: warning: --fruit-diameter: no fruit was localized, so the scale stays unknown", file=sys.stderr)
        return result, cameras, False
    cameras = scale_cameras(cameras, s)
    return fuse(cameras), cameras, True


def run(args: argparse.Namespace) -> int:
    check_viewer(args.spawn, args.serve)  # before any work: --spawn / --serve can show the result
    progress = not args.quiet
    views_dir = Path(args.views)
    out = Path(args.out)
    rrd = Path(args.rrd) if args.rrd else out / "recording.rrd"
    if args.min_views < 2:
        raise InputError("--min-views", None, None, f"must be at least 2, got {args.min_views}")
    if args.unexplained_misses < 0:
        raise InputError("--unexplained-misses", None, None,
                         f"must be 0 (never drop) or more, got {args.unexplained_misses}")
    if not (args.two_view_size_ratio == 0 or args.two_view_size_ratio >= 1):
        raise InputError("--two-view-size-ratio", None, None,
                         f"must be 0 (never drop) or at least 1, got {args.two_view_size_ratio:g}")

    # 1. validate every input before writing anything
    cameras = load_poses(args.poses, views_dir)
    scale_free = poses_are_scale_free(args.poses)
    if args.known_distance:
        from .metric_scale import known_distance_scale, scale_cameras

        cameras = scale_cameras(cameras, known_distance_scale(cameras, *args.known_distance))
    images = read_images(views_dir, cameras, str(args.poses))
    gt_records = load_ellipsoids(args.gt) if args.gt else None
    check_out_dir(out, rrd)
    if args.detections:
        unused = [flag for flag, v in (("--weights", args.weights), ("--scale", args.scale),
                                       ("--fruit-px", args.fruit_px),
                                       ("--flip-tta" if args.flip_tta else "--no-flip-tta", args.flip_tta is not None))
                  if v]
        if unused:
            print(f"{PROG}: warning: {', '.join(unused)} set how the detector runs; with --detections it does not "
                  "run, so they are ignored", file=sys.stderr)
        detections = load_detections(args.detections)
        check_detections_match_poses(detections, cameras, str(args.detections))
        check_object_ids(detections, str(args.detections))
        if args.score_thresh is not None:
            detections = {n: [d for d in ds if d.score is None or d.score >= args.score_thresh]
                          for n, ds in detections.items()}
    else:
        thresh = DEFAULT_SCORE_THRESH if args.score_thresh is None else args.score_thresh
        flip = DEFAULT_FLIP_TTA if args.flip_tta is None else args.flip_tta
        detections = run_detector(args.weights, images, progress, args.scale, args.fruit_px, thresh, flip)
    detections = {n: list(detections.get(n, [])) for n in cameras}  # every view, in the poses' order

    # a large run writes its recording and size plot through a helper process (fusion.output_worker)
    from .output_worker import OutputWorker, worth_a_worker

    worker = OutputWorker.start() if worth_a_worker(sum(map(len, detections.values())), images) else None
    try:
        _fuse_and_write(args, cameras, images, detections, gt_records, scale_free, out, rrd, progress, worker)
    finally:
        if worker is not None:
            worker.close()
    open_viewer(rrd, args.spawn, args.serve, PROG)
    return 0


def _fuse_and_write(args: argparse.Namespace, cameras, images, detections, gt_records, scale_free: bool,
                    out: Path, rrd: Path, progress: bool, worker) -> None:
    """Steps 2 and 3 of :func:`run`: fuse the detections, then write the output set (the recording and the
    size plot through ``worker`` when there is one)."""
    # 2. compute
    from .association import AssociationConfig
    from .pipeline import localize_detections
    from .report import build_report, report_markdown

    def fuse(cams):
        return localize_detections(cams, detections, min_views=args.min_views, use_sigma=not args.no_sigma,
                                   refine_poses=args.refine_poses, shape_prior=args.shape_prior,
                                   shape_prior_mode=args.shape_prior_mode,
                                   min_unexplained_misses=args.unexplained_misses or None,
                                   max_two_view_size_ratio=args.two_view_size_ratio or None,
                                   association=AssociationConfig(seed_min_score=args.seed_min_score),
                                   progress=progress)

    t0 = time.perf_counter()
    result = fuse(cameras)
    metric = not scale_free or bool(args.known_distance)
    if args.fruit_diameter is not None:
        result, cameras, metric = _rescale_to_fruit_diameter(result, cameras, args.fruit_diameter, fuse)
    units_note = "" if metric else UNITS_WARNING
    if units_note:
        print(f"{PROG}: warning: {UNITS_WARNING}", file=sys.stderr)
    t_pipeline = time.perf_counter() - t0
    report = None
    if gt_records is not None:
        kinds = [r.kind for r in gt_records]
        report = build_report([o.ellipsoid for o in result.objects], [o.id for o in result.objects],
                              [r.ellipsoid for r in gt_records], [r.id for r in gt_records], kinds)

    # 3. write: every output staged beside --out, then the set moved into place in one step (the recording
    # and the size plot by the output worker when there is one, while this process writes the rest)
    from quadric_slam.mesh_export import export_ellipsoids
    from quadric_slam.object_colors import object_colors

    from .fruit_table import fruit_csv, fruit_rows, summary_markdown, write_plot
    from .output_set import staged_output

    rows = fruit_rows(result.objects, detections, report)
    n_unloc = sum(len(u.detections) for u in result.unlocalized)
    text = summary_markdown(rows, n_unloc, units_note)
    if report is not None:
        text += "\n" + report_markdown(report, title="Errors against the ground truth").replace("# ", "## ", 1)
    with staged_output(out) as staged:
        d = staged.dir
        inside = _inside(rrd, out)
        rrd_staged = d / inside if inside else staged.outside(rrd)
        recording = recording_inputs(cameras, images, detections, result, gt_records, report, text)
        if worker is not None:
            worker.submit("recording", path=rrd_staged, **recording)
            worker.submit("plot", path=d / "fruit_sizes.png", rows=rows)
        save_detections(d / "detections.json", detections)
        doc = ellipsoids_document(result, args.refine_poses, "m" if metric else "model",
                                  detections_sha256=file_sha256(d / "detections.json"))
        atomic_write_json(d / "ellipsoids.json", doc, one_line_below=3)  # one line per field of an object
        if report is not None:
            atomic_write_json(d / "report.json", report)
        atomic_write_text(d / "report.md", text)
        atomic_write_text(d / "fruit.csv", fruit_csv(rows, report is not None))
        export_ellipsoids(d / "ellipsoids.ply", [o.ellipsoid for o in result.objects],
                          object_colors([o.id for o in result.objects]))
        if worker is None:
            write_plot(d / "fruit_sizes.png", rows)
            write_recording(rrd_staged, **recording)
        else:
            worker.wait()

    for w in result.warnings:
        print(f"{PROG}: warning: {w}", file=sys.stderr)
    if progress:
        msg = f"{PROG}: {len(result.objects)} objects from {result.n_detections} detections in {len(cameras)} views " \
              f"(pipeline {t_pipeline:.2f} s, with outputs {time.perf_counter() - t0:.2f} s); " \
              f"wrote {out}/ellipsoids.json, {rrd}"
        if report is not None:
            pos, size = report["mean"]["position_error_cm"], report["mean"]["size_error_percent"]
            msg += (f"; mean errors {pos if pos is not None else float('nan'):.2f} cm, "
                    f"{size if size is not None else float('nan'):.2f} %")
        print(msg, file=sys.stderr)


def _terminate(signum, frame):  # SIGTERM ends the run like Ctrl-C: staged outputs are cleaned up
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    import signal

    try:
        previous = signal.signal(signal.SIGTERM, _terminate)
    except ValueError:  # not the main thread: leave SIGTERM alone
        previous = None
    try:
        return _main(argv)
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _main(argv: list[str] | None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse: usage errors exit 2, --help exits 0
        return int(exc.code or 0)
    return run_command(PROG, lambda: run(args), error_prefix=f"{PROG}: error: ")


if __name__ == "__main__":
    sys.exit(main())
