"""Exact ray casting of ellipsoids, planar leaves and capsules (vectorised numpy).

One ray per pixel centre (DESIGN.md pixel convention: pixel ``(u, v)`` has its
centre at integer coordinates), cast from the camera centre through
``K^-1 [u, v, 1]``. Ray parameters ``t`` are camera depths (the ray direction has
unit camera-``z``), so ``t`` compares directly across primitives.

Primitives, all in world metres:

- **ellipsoids** (fruit): ``(center, radii, rotation)`` as in
  :mod:`quadric_slam.ellipsoid`; analytic ray-quadric intersection in the
  ellipsoid's unit-sphere frame. A pixel is covered exactly when its centre lies
  inside the projected ellipse ``C* = P Q* P^T``.
- **leaves**: planar lens shapes in the plane through ``center`` spanned by the
  unit axes ``e1`` (length) and ``e2`` (width): with ``x = (p-c).e1 / half_length``
  and ``y = (p-c).e2 / half_width`` a point is on the leaf when ``|x| <= 1`` and
  ``|y| <= (1 - x^2)`` (pointed at both ends, widest in the middle).
- **capsules** (branches, stems): a cylinder of ``radius`` around the segment
  ``p0 -> p1`` closed by two hemispheres.

Culling: each primitive gets a conservative image box (the exact projection's
box for an ellipsoid, the bounding sphere's for a leaf, the end spheres' for a
capsule); every (primitive, pixel-in-its-box) pair of a kind is then intersected
in one vectorised call and a scatter-min keeps the nearest hit per pixel. There
is no per-pixel or per-primitive Python loop.

Shadow rays (:func:`shadowed`, used by the domain-randomised look): from any
world points toward a directional light, through the same primitives and the
same intersection functions, culled by bounding spheres in the plane
perpendicular to the light.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from quadric_slam.camera import Camera
from quadric_slam.ellipsoid import dual_quadric_from_parts
from quadric_slam.projection import dual_conic, dual_conic_of_spheres

BACKGROUND = -1  # id buffer value where a ray hits nothing
OCCLUDER = -2  # id buffer value where a ray hits a leaf or a capsule

KIND_NONE, KIND_ELLIPSOID, KIND_LEAF, KIND_CAPSULE = 0, 1, 2, 3


@dataclass
class Primitives:
    """The renderable scene: ellipsoids (the objects), leaves and capsules (occluders)."""

    centers: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (N, 3)
    radii: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (N, 3)
    rotations: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))  # (N, 3, 3)
    leaf_centers: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (M, 3)
    leaf_e1: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (M, 3) unit length axis
    leaf_e2: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (M, 3) unit width axis
    leaf_half_length: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (M,)
    leaf_half_width: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (M,)
    capsule_p0: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (K, 3)
    capsule_p1: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (K, 3)
    capsule_radius: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (K,)

    def without_occluders(self) -> "Primitives":
        """The same ellipsoids with every leaf and capsule removed."""
        return Primitives(self.centers, self.radii, self.rotations)

    def only_ellipsoid(self, i: int) -> "Primitives":
        """Ellipsoid ``i`` alone (no other object, no occluder)."""
        return Primitives(self.centers[i : i + 1], self.radii[i : i + 1], self.rotations[i : i + 1])


@dataclass
class Hits:
    """Per-pixel result of a render, arrays of shape ``(height, width)`` (vectors add a last axis of 3)."""

    depth: np.ndarray  # camera depth of the nearest hit (inf: none)
    kind: np.ndarray  # KIND_* of the nearest hit
    index: np.ndarray  # index of the nearest primitive within its kind (-1: none)
    point: np.ndarray  # world hit point (3)
    normal: np.ndarray  # world unit normal facing the camera (3)
    # primitive-frame coordinates: unit sphere for ellipsoids, (x, y, 0) for leaves,
    # (s [m] along the axis, angle around it, 0) for capsules
    local: np.ndarray
    ray_dir: np.ndarray  # world ray direction (unit camera depth)

    @property
    def object_ids(self) -> np.ndarray:
        """The id buffer: ellipsoid index where an ellipsoid is nearest, OCCLUDER or BACKGROUND elsewhere."""
        ids = np.full(self.kind.shape, BACKGROUND, np.int32)
        ids[self.kind == KIND_ELLIPSOID] = self.index[self.kind == KIND_ELLIPSOID]
        ids[(self.kind == KIND_LEAF) | (self.kind == KIND_CAPSULE)] = OCCLUDER
        return ids


def pixel_rays(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Ray origin (3,) and world directions ``(H*W, 3)`` through every pixel centre, row-major."""
    u, v = np.meshgrid(np.arange(camera.width, dtype=float), np.arange(camera.height, dtype=float))
    pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], axis=1)
    d_cam = pix @ np.linalg.inv(camera.K).T
    d_cam /= d_cam[:, 2:3]  # unit depth: t is the camera z of the hit
    return camera.center, d_cam @ camera.camera_to_world[:3, :3].T


def _near_root(a: np.ndarray, half_b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Smallest positive root of ``a t^2 + 2 half_b t + c`` (inf where none); broadcasting arrays."""
    disc = half_b * half_b - a * c
    ok = disc >= 0
    sq = np.sqrt(np.where(ok, disc, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = (-half_b - sq) / a
        t1 = (-half_b + sq) / a
    t = np.where(t0 > 0, t0, t1)
    return np.where(ok & (t > 0), t, np.inf)


# Pairwise intersections: ``dirs`` (Q, 3) are ray directions and ``i`` (Q,) the primitive
# index of each (ray, primitive) pair; every function is elementwise over the Q pairs.

def intersect_ellipsoids(origin: np.ndarray, dirs: np.ndarray, i: np.ndarray, prims: Primitives) -> np.ndarray:
    """Ray depths ``(Q,)`` (inf: miss): solve ``|o' + t d'|^2 = 1`` in each ellipsoid's unit-sphere frame."""
    rot, rad = prims.rotations[i], prims.radii[i]
    o_local = np.einsum("qi,qij->qj", origin - prims.centers[i], rot) / rad
    d_local = np.einsum("qi,qij->qj", dirs, rot) / rad
    a = np.einsum("qj,qj->q", d_local, d_local)
    half_b = np.einsum("qj,qj->q", d_local, o_local)
    c = np.einsum("qj,qj->q", o_local, o_local) - 1.0
    return _near_root(a, half_b, c)


def intersect_leaves(origin: np.ndarray, dirs: np.ndarray, i: np.ndarray,
                     prims: Primitives) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ray depths ``(Q,)`` (inf: miss) and leaf-plane coordinates ``x, y`` (Q,) of the hit points."""
    e1, e2 = prims.leaf_e1[i], prims.leaf_e2[i]
    normal = np.cross(e1, e2)
    rel = prims.leaf_centers[i] - origin
    dn = np.einsum("qi,qi->q", dirs, normal)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.einsum("qi,qi->q", rel, normal) / dn
        x = (t * np.einsum("qi,qi->q", dirs, e1) - np.einsum("qi,qi->q", rel, e1)) / prims.leaf_half_length[i]
        y = (t * np.einsum("qi,qi->q", dirs, e2) - np.einsum("qi,qi->q", rel, e2)) / prims.leaf_half_width[i]
        inside = (np.abs(x) <= 1.0) & (np.abs(y) <= 1.0 - x * x) & (t > 0) & np.isfinite(t)
    return np.where(inside, t, np.inf), x, y


def intersect_capsules(origin: np.ndarray, dirs: np.ndarray, i: np.ndarray,
                       prims: Primitives) -> tuple[np.ndarray, np.ndarray]:
    """Ray depths ``(Q,)`` (inf: miss) and the axial position ``s`` in [0, L] (metres) of the hit."""
    p0 = prims.capsule_p0[i]
    axis = prims.capsule_p1[i] - p0
    length = np.linalg.norm(axis, axis=1)
    w = axis / length[:, None]
    r2 = prims.capsule_radius[i] ** 2
    m = origin - p0
    dd = np.einsum("qi,qi->q", dirs, dirs)
    dw = np.einsum("qi,qi->q", dirs, w)
    mw = np.einsum("qi,qi->q", m, w)
    md = np.einsum("qi,qi->q", dirs, m)
    mm = np.einsum("qi,qi->q", m, m)
    # infinite cylinder |m_perp + t d_perp|^2 = r^2, kept where the foot lies on the segment
    t_cyl = _near_root(dd - dw * dw, md - mw * dw, mm - mw * mw - r2)
    s_cyl = mw + np.where(np.isfinite(t_cyl), t_cyl, 0.0) * dw
    t_cyl = np.where((s_cyl >= 0) & (s_cyl <= length), t_cyl, np.inf)
    # the end spheres at p0 (offset m) and p1 (offset m - axis)
    t_s0 = _near_root(dd, md, mm - r2)
    m1 = m - axis
    t_s1 = _near_root(dd, np.einsum("qi,qi->q", dirs, m1), np.einsum("qi,qi->q", m1, m1) - r2)
    t = np.minimum(np.minimum(t_cyl, t_s0), t_s1)
    s = np.clip(mw + np.where(np.isfinite(t), t, 0.0) * dw, 0.0, length)
    return t, s


def _dual_conic_boxes(c: np.ndarray) -> np.ndarray:
    """Image bounding boxes ``(N, 4)`` ``[u0, v0, u1, v1]`` of dual conics ``C*`` ``(N, 3, 3)``: their tangent lines.

    ``C*`` comes from :mod:`quadric_slam.projection` (the one ``C* = P Q* P^T``).
    """
    with np.errstate(invalid="ignore", divide="ignore"):
        du = np.sqrt(c[:, 0, 2] ** 2 - c[:, 0, 0] * c[:, 2, 2])
        dv = np.sqrt(c[:, 1, 2] ** 2 - c[:, 1, 1] * c[:, 2, 2])
        u = np.stack([(c[:, 0, 2] - du) / c[:, 2, 2], (c[:, 0, 2] + du) / c[:, 2, 2]], 1)
        v = np.stack([(c[:, 1, 2] - dv) / c[:, 2, 2], (c[:, 1, 2] + dv) / c[:, 2, 2]], 1)
    return np.stack([u.min(1), v.min(1), u.max(1), v.max(1)], axis=1)


def _sphere_boxes(camera: Camera, centers: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Image boxes of spheres; the whole image (and beyond) where a sphere is not entirely in front."""
    c, depth = dual_conic_of_spheres(camera.P, centers, radii)
    boxes = _dual_conic_boxes(c)
    bad = (depth <= radii * 1.001) | ~np.all(np.isfinite(boxes), axis=1)
    boxes[bad] = [-np.inf, -np.inf, np.inf, np.inf]
    return boxes


def primitive_boxes(camera: Camera, prims: Primitives) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Conservative image boxes ``[u0, v0, u1, v1]`` of each ellipsoid, leaf and capsule (bounding-volume culling).

    Ellipsoids: the box of their exact projection; leaves: of their bounding sphere
    (radius = half-length); capsules: the union of their two end spheres' boxes.
    """
    if len(prims.centers):
        eb = _sphere_boxes(camera, prims.centers, prims.radii.max(axis=1))  # in-front test on the bounding sphere
        ok = np.isfinite(eb[:, 0])
        if ok.any():
            q = dual_quadric_from_parts(prims.centers[ok], prims.radii[ok], prims.rotations[ok])
            eb[ok] = _dual_conic_boxes(dual_conic(camera.P, q)[0])
    else:
        eb = np.zeros((0, 4))
    lb = (_sphere_boxes(camera, prims.leaf_centers, prims.leaf_half_length) if len(prims.leaf_centers)
          else np.zeros((0, 4)))
    if len(prims.capsule_p0):
        b0 = _sphere_boxes(camera, prims.capsule_p0, prims.capsule_radius)
        b1 = _sphere_boxes(camera, prims.capsule_p1, prims.capsule_radius)
        cb = np.concatenate([np.minimum(b0[:, :2], b1[:, :2]), np.maximum(b0[:, 2:], b1[:, 2:])], axis=1)
    else:
        cb = np.zeros((0, 4))
    return eb, lb, cb


def _pairs(boxes: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """(primitive index, flat pixel index) for every pixel centre inside each clipped box (vectorised)."""
    if len(boxes) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    b = np.nan_to_num(boxes, nan=0.0, posinf=1e6, neginf=-1e6)
    x0 = np.clip(np.ceil(b[:, 0] - 1.0), 0, width).astype(np.int64)
    y0 = np.clip(np.ceil(b[:, 1] - 1.0), 0, height).astype(np.int64)
    x1 = np.clip(np.floor(b[:, 2] + 1.0), -1, width - 1).astype(np.int64)
    y1 = np.clip(np.floor(b[:, 3] + 1.0), -1, height - 1).astype(np.int64)
    w = np.maximum(x1 - x0 + 1, 0)
    h = np.maximum(y1 - y0 + 1, 0)
    counts = w * h
    prim = np.repeat(np.arange(len(b)), counts)
    starts = np.cumsum(counts) - counts
    k = np.arange(counts.sum()) - np.repeat(starts, counts)
    wp = w[prim]
    pix = (y0[prim] + k // np.maximum(wp, 1)) * width + x0[prim] + k % np.maximum(wp, 1)
    return prim, pix


def cast(camera: Camera, prims: Primitives, cull: bool = True) -> Hits:
    """Render the id/depth/normal buffers of ``prims`` seen by ``camera`` (one ray per pixel centre).

    ``cull=True`` tests each primitive only against the pixels of its conservative
    image box (:func:`primitive_boxes`); ``cull=False`` tests every pixel (same result, slower).
    """
    h, w = camera.height, camera.width
    origin, dirs = pixel_rays(camera)
    n_pix = len(dirs)

    depth = np.full(n_pix, np.inf)
    kind = np.zeros(n_pix, np.int8)
    index = np.full(n_pix, -1, np.int32)

    # every (primitive, pixel) pair inside the primitive's image box, all kinds at once per kind
    boxes = primitive_boxes(camera, prims)
    if not cull:
        boxes = tuple(np.tile([-np.inf, -np.inf, np.inf, np.inf], (len(b), 1)) for b in boxes)
    fns = (
        (KIND_ELLIPSOID, lambda d, i: intersect_ellipsoids(origin, d, i, prims)),
        (KIND_LEAF, lambda d, i: intersect_leaves(origin, d, i, prims)[0]),
        (KIND_CAPSULE, lambda d, i: intersect_capsules(origin, d, i, prims)[0]),
    )
    for (k, fn), box in zip(fns, boxes):
        prim, pix = _pairs(box, w, h)
        if len(prim) == 0:
            continue
        t = fn(dirs[pix], prim)
        hit = np.isfinite(t)
        prim, pix, t = prim[hit], pix[hit], t[hit]
        best = np.full(n_pix, np.inf)
        np.minimum.at(best, pix, t)
        winner = t == best[pix]
        better = best < depth
        depth[better], kind[better] = best[better], k
        sel = winner & better[pix]
        index[pix[sel]] = prim[sel]

    point = np.zeros((n_pix, 3))
    normal = np.zeros((n_pix, 3))
    local = np.zeros((n_pix, 3))
    hit = np.isfinite(depth)
    point[hit] = origin + depth[hit, None] * dirs[hit]

    sel = kind == KIND_ELLIPSOID
    if sel.any():
        i = index[sel]
        rot, rad = prims.rotations[i], prims.radii[i]
        q = np.einsum("pi,pij->pj", point[sel] - prims.centers[i], rot) / rad  # on the unit sphere
        local[sel] = q
        normal[sel] = np.einsum("pij,pj->pi", rot, q / rad)
    sel = kind == KIND_LEAF
    if sel.any():
        i = index[sel]
        _, lx, ly = intersect_leaves(origin, dirs[sel], i, prims)
        local[sel, 0], local[sel, 1] = lx, ly
        normal[sel] = np.cross(prims.leaf_e1[i], prims.leaf_e2[i])
    sel = kind == KIND_CAPSULE
    if sel.any():
        i = index[sel]
        p0, p1 = prims.capsule_p0[i], prims.capsule_p1[i]
        axis = p1 - p0
        length = np.linalg.norm(axis, axis=1)
        s = intersect_capsules(origin, dirs[sel], i, prims)[1]
        wdir = axis / length[:, None]
        foot = p0 + s[:, None] * wdir
        radial = point[sel] - foot
        normal[sel] = radial
        # bark coordinates: along-axis fraction and the angle around the axis
        ref = np.cross(wdir, np.array([0.0, 0.0, 1.0]) + 1e-3)
        ref /= np.linalg.norm(ref, axis=1, keepdims=True)
        local[sel, 0] = s
        local[sel, 1] = np.arctan2(np.einsum("pi,pi->p", np.cross(ref, radial), wdir),
                                   np.einsum("pi,pi->p", ref, radial))
    norm = np.linalg.norm(normal, axis=1, keepdims=True)
    normal = np.divide(normal, norm, out=np.zeros_like(normal), where=norm > 0)
    facing = np.einsum("pi,pi->p", normal, dirs) > 0  # two-sided leaves: flip toward the camera
    normal[facing] *= -1

    def grid(a: np.ndarray) -> np.ndarray:
        return a.reshape((h, w) + a.shape[1:])

    return Hits(grid(depth), grid(kind), grid(index), grid(point), grid(normal), grid(local), grid(dirs))


def bounding_spheres(prims: Primitives) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every primitive's bounding sphere: ``(centers (P, 3), radii (P,), kind (P,) KIND_*,
    index within its kind (P,))``.

    Ellipsoids: centre and largest radius; leaves: centre and half-length (the lens
    lies within it since half-width <= half-length); capsules: the segment's midpoint
    and half its length plus the radius.
    """
    n, m, k = len(prims.centers), len(prims.leaf_centers), len(prims.capsule_p0)
    mid = (prims.capsule_p0 + prims.capsule_p1) / 2 if k else np.zeros((0, 3))
    cap_r = np.linalg.norm(prims.capsule_p1 - prims.capsule_p0, axis=1) / 2 + prims.capsule_radius if k else np.zeros(0)
    centers = np.concatenate([prims.centers.reshape(-1, 3), prims.leaf_centers.reshape(-1, 3), mid.reshape(-1, 3)])
    radii = np.concatenate([prims.radii.max(axis=1) if n else np.zeros(0), prims.leaf_half_length.reshape(-1), cap_r])
    kind = np.concatenate([np.full(n, KIND_ELLIPSOID), np.full(m, KIND_LEAF), np.full(k, KIND_CAPSULE)]).astype(np.int8)
    index = np.concatenate([np.arange(n), np.arange(m), np.arange(k)])
    return centers, radii, kind, index


def shadowed(points: np.ndarray, toward_light: np.ndarray, prims: Primitives, own_kind: np.ndarray | None = None,
             own_index: np.ndarray | None = None, eps: float = 1e-5) -> np.ndarray:
    """Shadow rays: ``(P,)`` bool, True where the ray from ``points[p]`` toward a directional light hits a primitive.

    ``points`` (P, 3) world points, ``toward_light`` (3,) the direction toward the
    light (a sun: every shadow ray is parallel). A point's own primitive
    (``own_kind[p]``, ``own_index[p]``, as in :class:`Hits`) is skipped: self-shadowing
    of a convex fruit is the Lambert term's job, and a leaf does not shadow itself.
    The ray starts ``eps`` metres toward the light. Culling: in the plane
    perpendicular to the light, a primitive can only block the points within its
    bounding sphere's projected disc (found by one sort and a range search per
    primitive, vectorised), and only points not in front of the whole sphere.
    """
    points = np.asarray(points, float).reshape(-1, 3)
    n_pts = len(points)
    out = np.zeros(n_pts, bool)
    centers, radii, kinds, index = bounding_spheres(prims)
    if n_pts == 0 or len(centers) == 0:
        return out
    light = np.asarray(toward_light, float) / np.linalg.norm(toward_light)
    helper = np.array([1.0, 0.0, 0.0]) if abs(light[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    a = np.cross(light, helper)
    a /= np.linalg.norm(a)
    b = np.cross(light, a)
    pu, pv, pl = points @ a, points @ b, points @ light
    su, sv, sl = centers @ a, centers @ b, centers @ light

    order = np.argsort(pu, kind="stable")
    pu_sorted = pu[order]
    lo = np.searchsorted(pu_sorted, su - radii, side="left")
    hi = np.searchsorted(pu_sorted, su + radii, side="right")
    counts = np.maximum(hi - lo, 0)
    prim = np.repeat(np.arange(len(centers)), counts)
    starts = np.cumsum(counts) - counts
    k = np.arange(counts.sum()) - np.repeat(starts, counts)
    pt = order[np.repeat(lo, counts) + k]
    keep = ((pu[pt] - su[prim]) ** 2 + (pv[pt] - sv[prim]) ** 2 <= radii[prim] ** 2) & (sl[prim] + radii[prim] > pl[pt])
    if own_kind is not None and own_index is not None:
        own_kind, own_index = np.asarray(own_kind).reshape(-1), np.asarray(own_index).reshape(-1)
        keep &= ~((own_kind[pt] == kinds[prim]) & (own_index[pt] == index[prim]))
    prim, pt = prim[keep], pt[keep]
    origins = points[pt] + eps * light
    fns = (
        (KIND_ELLIPSOID, lambda o, d, i: intersect_ellipsoids(o, d, i, prims)),
        (KIND_LEAF, lambda o, d, i: intersect_leaves(o, d, i, prims)[0]),
        (KIND_CAPSULE, lambda o, d, i: intersect_capsules(o, d, i, prims)[0]),
    )
    for kind, fn in fns:
        sel = kinds[prim] == kind
        if not sel.any():
            continue
        q = pt[sel]
        t = fn(origins[sel], np.broadcast_to(light, (len(q), 3)), index[prim[sel]])
        out[q[np.isfinite(t)]] = True
    return out
