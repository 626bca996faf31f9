"""2D detections in their object's colour, grey without one, dimmed by score; the fruit table in the recording."""
from __future__ import annotations

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from rerun.chunk import RrdReader

from quadric_slam import rerun_log


def _rgba(packed: int) -> tuple[int, int, int, int]:
    """A Rerun ``Color`` component (0xRRGGBBAA) as a tuple."""
    return ((packed >> 24) & 255, (packed >> 16) & 255, (packed >> 8) & 255, packed & 255)


def _columns(path) -> dict[str, list]:
    """``entity:column`` -> the first row's value, over every chunk of the recording."""
    out = {}
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch()
        for f in batch.schema:
            out[f"{chunk.entity_path}:{f.name}"] = batch.column(f.name).to_pylist()[0]
    return out


def _find(cols: dict[str, list], entity: str, suffix: str):
    hits = [v for k, v in cols.items() if k.startswith(entity + ":") and k.endswith(suffix)]
    assert len(hits) == 1, (entity, suffix, sorted(cols))
    return hits[0]


def _views(node) -> list[rrb.View]:
    if isinstance(node, rrb.View):
        return [node]
    return [v for c in getattr(node, "contents", []) or [] for v in _views(c)]


def test_object_ids_per_detection_from_the_association():
    ids = rerun_log.detection_object_ids({"a.png": 3, "b.png": 2, "c.png": 0},
                                         {7: [("a.png", 2), ("b.png", 0)], 4: [("a.png", 0)]})
    assert ids == {"a.png": [4, None, 7], "b.png": [7, None], "c.png": []}


def test_colours_are_the_object_colours_grey_without_object():
    object_ids = [3, None, 0, 3]
    rgba = rerun_log.detection_colors(object_ids, [0.95, 0.9, None, 1.0])
    assert rgba.shape == (4, 4) and rgba.dtype == np.uint8
    palette = rerun_log.object_colors([0, 3])
    assert np.array_equal(rgba[0, :3], palette[1]) and np.array_equal(rgba[3, :3], palette[1])
    assert np.array_equal(rgba[2, :3], palette[0])
    assert tuple(rgba[1, :3]) == rerun_log.UNLOCALIZED_COLOR
    assert not np.array_equal(palette[0], palette[1])
    assert np.all(rgba[:, 3] == 255)  # high scores and no score: full strength


def test_low_scores_are_dimmed_monotonically():
    scores = [0.0, 0.2, 0.5, rerun_log.FULL_SCORE, 1.0, None]
    alpha = rerun_log.detection_colors([1] * len(scores), scores)[:, 3].astype(int)
    assert alpha[0] == round(255 * rerun_log.MIN_WEIGHT)
    assert alpha[0] < alpha[1] < alpha[2] < alpha[3]
    assert alpha[3] == alpha[4] == alpha[5] == 255
    weights = rerun_log.score_weights(scores)
    assert np.all((weights >= rerun_log.MIN_WEIGHT) & (weights <= 1.0))


def test_logged_ellipses_carry_colours_labels_and_show_them(tmp_path):
    path = tmp_path / "rec.rrd"
    rec = rerun_log.new_recording()
    rec.save(str(path))
    ellipses = np.array([[40.0, 30, 10, 6, 0.2], [80, 60, 12, 8, -0.4], [20, 90, 5, 4, 1.0]])
    object_ids = [5, None, 2]
    scores = [0.9, 0.1, 0.4]
    rerun_log.log_detections(rec, "view_000.png", ellipses, scores, object_ids)
    rec.flush()
    rec.disconnect()
    cols = _columns(path)
    ent = "/" + rerun_log.camera_entity("view_000.png") + "/image/detections"
    colours = np.array([_rgba(c) for c in _find(cols, ent, "LineStrips2D:colors")], np.uint8)
    assert np.array_equal(colours, rerun_log.detection_colors(object_ids, scores))
    assert _find(cols, ent, "LineStrips2D:labels") == ["#5", "", "#2"]
    assert _find(cols, ent, "LineStrips2D:show_labels") == [True]
    radii = np.abs(_find(cols, ent, "LineStrips2D:radii"))
    assert radii[0] > radii[2] > radii[1]  # thinner as the score falls


def test_without_association_detections_keep_the_detection_colour_and_score_labels(tmp_path):
    path = tmp_path / "rec.rrd"
    rec = rerun_log.new_recording()
    rec.save(str(path))
    rerun_log.log_detections(rec, "v.png", np.array([[40.0, 30, 10, 6, 0.2]]), [0.42])
    rec.flush()
    rec.disconnect()
    cols = _columns(path)
    ent = "/" + rerun_log.camera_entity("v.png") + "/image/detections"
    assert _rgba(_find(cols, ent, "LineStrips2D:colors")[0])[:3] == rerun_log.DETECTION_COLOR
    assert _find(cols, ent, "LineStrips2D:labels") == ["0.42"]


def test_report_is_a_markdown_document_shown_by_the_default_blueprint(tmp_path):
    path = tmp_path / "rec.rrd"
    rec = rerun_log.new_recording()
    rec.save(str(path))
    text = "# Fruit found\n\n| id | x |\n|---|---|\n| 0 | 0.1 |\n"
    rerun_log.log_report(rec, text)
    rec.flush()
    rec.disconnect()
    cols = _columns(path)
    ent = "/" + rerun_log.REPORT_ENTITY
    assert _find(cols, ent, "TextDocument:text") == [text]
    assert _find(cols, ent, "TextDocument:media_type") == ["text/markdown"]
    with_table = _views(rerun_log.default_blueprint(["a.png", "b.png"], report=True).root_container)
    docs = [v for v in with_table if isinstance(v, rrb.TextDocumentView)]
    assert [v.origin for v in docs] == [rerun_log.REPORT_ENTITY]
    assert sum(isinstance(v, rrb.Spatial2DView) for v in with_table) == 2
    assert sum(isinstance(v, rrb.Spatial3DView) for v in with_table) == 1
    without = _views(rerun_log.default_blueprint(["a.png"]).root_container)
    assert not any(isinstance(v, rrb.TextDocumentView) for v in without)
    assert isinstance(rerun_log.default_blueprint([], report=True), rr.blueprint.Blueprint)
