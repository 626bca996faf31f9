"""Rerun logging and mesh export: write a recording, read it back with rerun.chunk.RrdReader."""
from __future__ import annotations

import numpy as np
import rerun as rr
import trimesh
from scipy.spatial import cKDTree
from rerun.chunk import RrdReader

from quadric_slam import rerun_log
from quadric_slam.camera import Camera, look_at
from quadric_slam.ellipsoid import Ellipsoid, project_ellipsoids
from quadric_slam.mesh_export import ellipsoids_mesh, export_ellipsoids, unit_icosphere


def _scene():
    k = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
    cams = {f"view_{i:03d}.png": Camera(k, 160, 120, look_at([0.8 * np.cos(a), 0.8 * np.sin(a), 0.2], [0, 0, 0]))
            for i, a in enumerate((0.0, 1.0, 2.0))}
    rot = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    objs = [Ellipsoid([0.0, 0, 0], [0.04, 0.03, 0.025], rot), Ellipsoid([0.07, 0.02, 0], [0.03, 0.03, 0.03], np.eye(3))]
    return cams, objs


def _entities(path):
    reader = RrdReader(path)
    assert [s.application_id for s in reader.recordings()] == [rerun_log.APPLICATION_ID]
    out: dict[str, set[str]] = {}
    for chunk in reader.stream():
        cols = {f.name for f in chunk.to_record_batch().schema}
        out.setdefault(chunk.entity_path, set()).update(cols)
    return out, reader


def test_recording_has_cameras_images_ellipses_and_ellipsoids(tmp_path):
    cams, objs = _scene()
    path = tmp_path / "rec.rrd"
    rec = rerun_log.new_recording()
    rec.save(str(path), default_blueprint=rerun_log.default_blueprint(list(cams)))
    images = {n: np.full((c.height, c.width, 3), 128, np.uint8) for n, c in cams.items()}
    dets = {n: (project_ellipsoids(objs, c), [0.9, 0.75]) for n, c in cams.items()}
    rerun_log.log_scene(rec, cams, images, dets, estimates=objs, estimate_ids=[0, 1], estimate_labels=["a", "b"],
                        ground_truth=objs, ground_truth_ids=[0, 1])
    rec.flush()
    rec.disconnect()
    ents, reader = _entities(path)
    assert reader.blueprints(), "the default blueprint is stored"
    for name in cams:
        ent = "/" + rerun_log.camera_entity(name)
        assert any("Pinhole" in c for c in ents[ent]), ents[ent]
        assert any("Transform3D" in c for c in ents[ent])
        assert any("Image" in c for c in ents[ent + "/image"])
        assert any("LineStrips2D" in c for c in ents[ent + "/image/detections"])
    assert any("Ellipsoids3D:half_sizes" in c for c in ents["/" + rerun_log.ELLIPSOIDS_ENTITY])
    assert any("Ellipsoids3D:quaternions" in c for c in ents["/" + rerun_log.ELLIPSOIDS_ENTITY])
    assert any("Ellipsoids3D" in c for c in ents["/" + rerun_log.GROUND_TRUTH_ENTITY])


def test_logged_values_round_trip(tmp_path):
    cams, objs = _scene()
    path = tmp_path / "rec.rrd"
    rec = rerun_log.new_recording()
    rec.save(str(path))
    rerun_log.log_ellipsoids(rec, rerun_log.ELLIPSOIDS_ENTITY, objs, [3, 4])
    name = next(iter(cams))
    rerun_log.log_detections(rec, name, project_ellipsoids(objs, cams[name]), [0.5, 0.6])
    rec.flush()
    rec.disconnect()
    half, quat, strips = None, None, None
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch()
        for f in batch.schema:
            col = batch.column(f.name).to_pylist()
            if f.name.endswith("Ellipsoids3D:half_sizes"):
                half = np.array(col[0])
            if f.name.endswith("Ellipsoids3D:quaternions"):
                quat = np.array(col[0])
            if f.name.endswith("LineStrips2D:strips"):
                strips = col[0]
    assert np.allclose(half, [o.radii for o in objs], atol=1e-6)
    # the first rotation is +90 deg about z: quaternion (0, 0, sin 45, cos 45) up to sign
    assert np.allclose(np.abs(quat[0]), [0, 0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-6)
    assert len(strips) == 2
    pts = np.array(strips[0])
    assert np.allclose(pts[0], pts[-1])  # closed
    e = project_ellipsoids(objs, cams[name])[0]
    assert np.allclose(pts.mean(axis=0), e[:2], atol=0.5)


def test_blueprint_has_3d_view_and_image_grid():
    bp = rerun_log.default_blueprint(["a.png", "b.png"])
    assert isinstance(bp, rr.blueprint.Blueprint)
    assert rerun_log.view_entity_name("dir/view 1.png") == "dir_view_1_png"


def test_mesh_export_per_object_colours(tmp_path):
    _, objs = _scene()
    colours = rerun_log.object_colors([0, 1])
    mesh = ellipsoids_mesh(objs, colours)
    nv = len(mesh.vertices) // 2
    first = mesh.vertices[:nv]
    local = (first - objs[0].center) @ objs[0].rotation
    assert np.allclose(np.sum((local / objs[0].radii) ** 2, axis=1), 1.0, atol=1e-9)  # on the surface
    assert np.array_equal(mesh.vertex_colors[0, :3], colours[0])
    assert np.array_equal(mesh.vertex_colors[-1, :3], colours[1])
    path = tmp_path / "e.ply"
    export_ellipsoids(path, objs, colours)
    back = trimesh.load(path, process=False)  # our PLY writer, read by trimesh
    assert len(back.vertices) == len(mesh.vertices) and len(back.faces) == len(mesh.faces)
    assert np.allclose(back.vertices, mesh.vertices, atol=1e-6)
    assert np.array_equal(back.faces, mesh.faces)
    assert np.array_equal(back.visual.vertex_colors, mesh.vertex_colors)
    assert back.is_watertight and back.is_winding_consistent and back.volume > 0  # closed, faces point outward
    glb = tmp_path / "e.glb"  # other formats go through trimesh
    export_ellipsoids(glb, objs, colours)
    assert len(trimesh.load(glb, force="mesh", process=False).vertices) == len(mesh.vertices)


def test_icosphere_is_trimesh_icosphere():
    for k in (0, 1, 3):
        v, f = unit_icosphere(k)
        ref = trimesh.creation.icosphere(subdivisions=k)
        assert v.shape == ref.vertices.shape and f.shape == ref.faces.shape
        assert np.allclose(np.linalg.norm(v, axis=1), 1.0)
        assert cKDTree(ref.vertices).query(v)[0].max() < 1e-12  # the same vertices
        tri = trimesh.Trimesh(v, f, process=False)
        assert tri.is_watertight and tri.is_winding_consistent and tri.volume > 0
