"""Scene-level domain randomisation of the fruit renderer (``generate-fruit --domain-randomize``).

Training data that should carry over to real orchard photos. Only the *scene* is
randomised; camera-level effects (white balance, exposure, sensor noise, blur,
JPEG) are left to the detector's training augmentation. The fruit, branches,
stems and cameras of a scene are exactly the default ones (same seed, same
geometry); :func:`randomize_cluster` adds leaves and draws a new look from its
own random stream, and :func:`shade_scene` renders it.

- **Fruit colours** (HSV, per fruit, then jittered in hue/saturation/value):
  apples red (35 %; second colour dark red or yellow-green patches), green
  (25 %), yellow (10 %) or red blushed on green (30 %; blush on one side, 20-70 %
  coverage); pears green-yellow (30 % with a faint red-brown blush, 15 % red
  pears); oranges orange (15 % green-tinged); peaches yellow-orange with a red
  blush; lemons yellow to greenish; mangoes a green-to-red axial gradient.
  Texture jitter per fruit: blotch amplitude and frequency, blush direction and
  coverage, lenticel speckle (density, contrast, light or brown), gloss.
- **Light**, one per scene: ``sun`` (50 %; 4000-6500 K direct light 0.75-1.15,
  elevation 15-85 deg, bluish ambient 0.2-0.4, hard cast shadows: a shadow ray
  from every lit hit point toward the sun through the same fruit, leaves and
  branches, :func:`eval.render.shadowed`; ambient only in shadow), ``shade``
  (25 %; 7000-11000 K, mostly ambient 0.5-0.8, weak direct 0.08-0.25, no cast
  shadows) or ``overcast`` (25 %; 5500-7500 K, diffuse ambient 0.55-0.85 with a
  sky term brighter on upward normals, direct 0.1-0.3, no cast shadows).
- **Backgrounds**, per view: 60 % a patch of a real photo of a *train* split
  (``REAL_ROOT/acfr_apples/train``, ``REAL_ROOT/pear640/train``; the val splits
  are never read) that contains no annotated fruit box grown by 3 % of the
  photo's shorter side (:func:`pick_free_patch`) and is not mostly blown-out
  sky, resized to the image and blurred out of focus; otherwise the procedural
  orchard (:func:`eval.textures.orchard_background`), tinted by the light. A
  missing real folder falls back to procedural with one warning.
- **Foliage**: 15-50 leaves more around the cluster (40-110 in all) and 12-34
  leaves between the cluster and the cameras (spread over the views, centred
  within 0.5-1.0 cluster radius + 0-5 cm toward a camera, facing it roughly),
  so more fruit is partly hidden. Leaf colours: dark, mid and bright green,
  yellowish and sunlit; a scene-level hue/value shift; glossy in the sun.

Everything is drawn from the generators passed in (the scene's and the view's),
so a seed gives the same bytes at any worker count.
"""
from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from detector.coco_format import read_ellipse_coco_set

from .render import KIND_CAPSULE, KIND_ELLIPSOID, KIND_LEAF, Primitives, shadowed
from .textures import hsv_color, orchard_background, value_noise

DEFAULT_REAL_ROOT = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
REAL_SETS = ("acfr_apples", "pear640")  # only their train splits are read
REAL_PATCH_FRACTION = (0.2, 0.6)  # patch side as a fraction of the photo's shorter side
REAL_BOX_MARGIN = 0.03  # fruit boxes grown by this fraction of the shorter side
MAX_SKY_FRACTION = 0.6  # patches with more blown-out (all channels > 0.92) pixels are redrawn
P_REAL_BACKGROUND = 0.6
LIGHT_MODES = ("sun", "shade", "overcast")
LIGHT_MODE_P = (0.5, 0.25, 0.25)
EXTRA_LEAVES = (15, 50)
FRONT_LEAVES = (12, 34)


# ---------------------------------------------------------------------------------------------- look
@dataclass
class SceneLook:
    """The randomised appearance of one scene (lights in linear RGB, per-fruit texture parameters)."""

    mode: str  # "sun", "shade" or "overcast"
    sun: np.ndarray  # (3,) unit direction toward the sun
    sun_rgb: np.ndarray  # (3,) direct light colour x intensity
    ambient_rgb: np.ndarray  # (3,) ambient light colour x intensity
    sky: float  # share of the ambient that comes from above (brighter on upward normals)
    shadows: bool  # cast shadow rays toward the sun
    background_gain: np.ndarray  # (3,) gain on the background (light colour and level)
    fruit_mode: np.ndarray  # (N,) 0 patches, 1 directional blush, 2 axial gradient
    fruit_amp: np.ndarray  # (N,) blotch amplitude
    fruit_offset: np.ndarray  # (N,) coverage of the second colour (added to the mix)
    fruit_freq: np.ndarray  # (N,) blotch frequency multiplier
    blush_dir: np.ndarray  # (N, 3) blush direction in the fruit's frame
    speckle: np.ndarray  # (N, 3, 4) three (frequency vector, phase) rows: lenticels where their product is high
    speckle_threshold: np.ndarray  # (N,)
    speckle_strength: np.ndarray  # (N,)
    speckle_rgb: np.ndarray  # (N, 3)
    gloss: np.ndarray  # (N,) specular strength
    shininess: np.ndarray  # (N,)
    leaf_gloss: float
    real_root: str | None  # where real backgrounds come from (None: DEFAULT_REAL_ROOT)


def kelvin_rgb(kelvin: float) -> np.ndarray:
    """Colour (3,) of a black body at ``kelvin`` (Tanner Helland's fit), normalised to unit luminance."""
    t = kelvin / 100.0
    r = 255.0 if t <= 66 else 329.698727446 * (t - 60) ** -0.1332047592
    g = 99.4708025861 * np.log(t) - 161.1195681661 if t <= 66 else 288.1221695283 * (t - 60) ** -0.0755148492
    b = 255.0 if t >= 66 else (0.0 if t <= 19 else 138.5177312231 * np.log(t - 10) - 305.0447927307)
    rgb = np.clip(np.array([r, g, b]), 0, 255) / 255.0
    return rgb / (rgb @ np.array([0.2126, 0.7152, 0.0722]))


def sample_light(rng: np.random.Generator, mode: str | None = None) -> dict:
    """One scene light (see the module docstring): keys of :class:`SceneLook` from ``mode`` to ``background_gain``."""
    mode = mode or LIGHT_MODES[int(rng.choice(len(LIGHT_MODES), p=LIGHT_MODE_P))]
    if mode == "sun":
        el, kelvin, direct, ambient, sky = (rng.uniform(15, 85), rng.uniform(4000, 6500), rng.uniform(0.75, 1.15),
                                            rng.uniform(0.2, 0.4), rng.uniform(0.2, 0.5))
        amb_color = kelvin_rgb(rng.uniform(8000, 14000))  # blue sky light in the shadows
        gain = rng.uniform(0.95, 1.35)
    elif mode == "shade":
        el, kelvin, direct, ambient, sky = (rng.uniform(30, 90), rng.uniform(7000, 11000), rng.uniform(0.08, 0.25),
                                            rng.uniform(0.5, 0.8), rng.uniform(0.2, 0.5))
        amb_color = kelvin_rgb(kelvin)
        gain = rng.uniform(0.55, 0.9)
    elif mode == "overcast":
        el, kelvin, direct, ambient, sky = (rng.uniform(45, 90), rng.uniform(5500, 7500), rng.uniform(0.1, 0.3),
                                            rng.uniform(0.55, 0.85), rng.uniform(0.4, 0.8))
        amb_color = kelvin_rgb(kelvin)
        gain = rng.uniform(0.8, 1.15)
    else:
        raise ValueError(f"unknown light mode {mode!r} (expected one of {LIGHT_MODES})")
    el = np.deg2rad(el)
    az = rng.uniform(0, 2 * np.pi)
    sun = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    sun_color = kelvin_rgb(kelvin)
    return {"mode": mode, "sun": sun, "sun_rgb": sun_color * direct, "ambient_rgb": amb_color * ambient,
            "sky": float(sky), "shadows": mode == "sun", "background_gain": gain * (0.6 + 0.4 * sun_color)}


def _hsv(rng: np.random.Generator, h: tuple, s: tuple, v: tuple) -> np.ndarray:
    return np.array([rng.uniform(*h), rng.uniform(*s), rng.uniform(*v)])


def sample_fruit_look(rng: np.random.Generator, kind: str) -> tuple[np.ndarray, np.ndarray, int, float]:
    """One fruit's two HSV colours (base, second), mix mode and coverage offset (see the module docstring)."""
    u = rng.random()
    mode, offset = 0, rng.uniform(-0.45, -0.15)
    if kind == "apple":
        if u < 0.35:  # red, with dark-red streaks or yellow-green patches
            base = _hsv(rng, (0.96, 1.02), (0.55, 0.9), (0.35, 0.75))
            second = (_hsv(rng, (0.97, 1.01), (0.7, 0.95), (0.2, 0.4)) if rng.random() < 0.5
                      else _hsv(rng, (0.12, 0.2), (0.5, 0.8), (0.5, 0.8)))
            offset = rng.uniform(-0.5, -0.2)
        elif u < 0.6:  # green
            base = _hsv(rng, (0.19, 0.28), (0.4, 0.8), (0.45, 0.85))
            second = _hsv(rng, (0.13, 0.18), (0.5, 0.8), (0.6, 0.9))
        elif u < 0.7:  # yellow
            base = _hsv(rng, (0.11, 0.17), (0.5, 0.85), (0.7, 0.95))
            second = (_hsv(rng, (0.17, 0.22), (0.5, 0.8), (0.6, 0.85)) if rng.random() < 0.6
                      else _hsv(rng, (0.0, 0.05), (0.5, 0.8), (0.6, 0.85)))
        else:  # red blush on green
            base = _hsv(rng, (0.16, 0.26), (0.4, 0.8), (0.5, 0.85))
            second = _hsv(rng, (0.96, 1.02), (0.5, 0.85), (0.4, 0.75))
            mode, offset = 1, rng.uniform(-0.3, 0.2)
    elif kind == "pear":
        base = _hsv(rng, (0.14, 0.25), (0.35, 0.75), (0.5, 0.85))
        if u < 0.15:  # red pear
            base, second, offset = _hsv(rng, (0.97, 1.04), (0.45, 0.75), (0.35, 0.65)), base, rng.uniform(-0.5, -0.2)
        elif u < 0.45:  # faint blush
            second, mode, offset = _hsv(rng, (0.0, 0.06), (0.45, 0.7), (0.5, 0.7)), 1, rng.uniform(-0.6, -0.25)
        else:
            second = _hsv(rng, (0.12, 0.16), (0.5, 0.8), (0.6, 0.9))
    elif kind == "orange":
        base = _hsv(rng, (0.06, 0.09), (0.8, 0.95), (0.75, 0.95))
        second = (_hsv(rng, (0.16, 0.22), (0.6, 0.85), (0.5, 0.8)) if u < 0.15
                  else _hsv(rng, (0.07, 0.1), (0.8, 0.95), (0.7, 0.9)))
    elif kind == "peach":
        base = _hsv(rng, (0.07, 0.11), (0.5, 0.75), (0.8, 0.95))
        second = _hsv(rng, (0.97, 1.02), (0.6, 0.85), (0.55, 0.8))
        mode, offset = 1, rng.uniform(-0.2, 0.3)
    elif kind == "lemon":
        base = (_hsv(rng, (0.13, 0.17), (0.7, 0.9), (0.8, 0.95)) if u < 0.7
                else _hsv(rng, (0.17, 0.22), (0.6, 0.85), (0.6, 0.85)))
        second = _hsv(rng, (0.16, 0.2), (0.7, 0.9), (0.7, 0.9))
    elif kind == "mango":
        base = _hsv(rng, (0.2, 0.3), (0.55, 0.85), (0.45, 0.7))
        second = _hsv(rng, (0.0, 0.08), (0.6, 0.9), (0.6, 0.85))
        mode, offset = 2, rng.uniform(-0.3, 0.3)
    else:
        base, second = _hsv(rng, (0, 1), (0.3, 0.9), (0.4, 0.9)), _hsv(rng, (0, 1), (0.3, 0.9), (0.4, 0.9))
    return base, second, mode, float(offset)


def sample_leaf_colors(rng: np.random.Generator, m: int) -> np.ndarray:
    """``(m, 3)`` RGB leaf colours: dark / mid / bright green, yellowish and sunlit, with a scene-level shift."""
    dh, dv = rng.uniform(-0.03, 0.03), rng.uniform(0.8, 1.2)
    ranges = [((0.24, 0.34), (0.5, 0.9), (0.12, 0.32)),  # dark green
              ((0.22, 0.32), (0.45, 0.85), (0.3, 0.55)),  # mid green
              ((0.18, 0.26), (0.45, 0.85), (0.5, 0.75)),  # bright green
              ((0.14, 0.2), (0.45, 0.8), (0.5, 0.8)),  # yellowish
              ((0.2, 0.3), (0.25, 0.5), (0.65, 0.9))]  # sunlit / glossy
    p = np.array([0.3, 0.32, 0.18, 0.1, 0.1])
    out = np.zeros((m, 3))
    for j in range(m):
        h, s, v = ranges[int(rng.choice(len(ranges), p=p))]
        out[j] = hsv_color(rng.uniform(*h) + dh, rng.uniform(*s), rng.uniform(*v) * dv)
    return out


def sample_look(rng: np.random.Generator, kinds: list[str], mode: str | None = None,
                real_root: str | None = None) -> tuple[SceneLook, np.ndarray]:
    """The scene's :class:`SceneLook` and the fruit colours ``(N, 2, 3)`` RGB (base, second)."""
    n = len(kinds)
    light = sample_light(rng, mode)
    colors = np.zeros((n, 2, 3))
    fmode, offset = np.zeros(n, np.int64), np.zeros(n)
    for i, k in enumerate(kinds):
        base, second, fmode[i], offset[i] = sample_fruit_look(rng, k)
        jitter = np.array([rng.normal(0, 0.012), rng.normal(0, 0.05), rng.normal(0, 0.06)])  # per-fruit HSV jitter
        colors[i, 0] = hsv_color(*(base + jitter))
        colors[i, 1] = hsv_color(*(second + jitter * [1, 0.5, 1]))
    speckle = np.concatenate([_unit(rng, 3 * n).reshape(n, 3, 3) * rng.uniform(18, 40, (n, 3, 1)),
                              rng.uniform(0, 2 * np.pi, (n, 3, 1))], axis=2)
    light_spot = rng.random(n) < np.where(np.isin(kinds, ("pear",)), 0.3, 0.7)
    speckle_rgb = np.where(light_spot[:, None], np.array([0.95, 0.9, 0.7]), np.array([0.35, 0.25, 0.12]))
    look = SceneLook(
        **light,
        fruit_mode=fmode, fruit_amp=rng.uniform(0.3, 1.1, n), fruit_offset=offset, fruit_freq=rng.uniform(0.7, 2.0, n),
        blush_dir=_unit(rng, n), speckle=speckle, speckle_threshold=rng.uniform(0.15, 0.45, n),
        speckle_strength=rng.uniform(0.0, 0.6, n) * (rng.random(n) < 0.8), speckle_rgb=speckle_rgb,
        gloss=rng.uniform(0.03, 0.35, n), shininess=rng.uniform(12, 60, n), leaf_gloss=float(rng.uniform(0.0, 0.25)),
        real_root=None if real_root is None else str(real_root),
    )
    return look, colors


# ---------------------------------------------------------------------------------------------- foliage
def _unit(rng: np.random.Generator, n: int) -> np.ndarray:
    v = rng.standard_normal((n, 3))
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def extra_leaves(rng: np.random.Generator, centers: np.ndarray, bound: np.ndarray, radius: float,
                 poses: list[np.ndarray]) -> tuple[np.ndarray, ...]:
    """More leaves around the cluster and leaves in front toward the cameras:
    ``(centers, e1, e2, half_length, half_width)``."""
    pts, normals = [], []
    zone = radius + 0.07
    m = int(rng.integers(EXTRA_LEAVES[0], EXTRA_LEAVES[1] + 1))
    tries = 0
    while len(pts) < m and tries < 50 * m:
        tries += 1
        p = _unit(rng, 1)[0] * zone * rng.random() ** (1 / 3)
        if np.all(np.linalg.norm(centers - p, axis=1) > bound + 0.01):
            pts.append(p), normals.append(_unit(rng, 1)[0])
    n_front = int(rng.integers(FRONT_LEAVES[0], FRONT_LEAVES[1] + 1)) if poses else 0
    for j in range(n_front):
        eye = np.asarray(poses[j % len(poses)])[:3, 3]
        d = eye / np.linalg.norm(eye)
        helper = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        a = np.cross(d, helper)
        a /= np.linalg.norm(a)
        b = np.cross(d, a)
        for _attempt in range(20):
            r, phi = 0.9 * radius * np.sqrt(rng.random()), rng.uniform(0, 2 * np.pi)
            p = d * (radius * rng.uniform(0.5, 1.0) + rng.uniform(0.0, 0.05)) + r * (np.cos(phi) * a + np.sin(phi) * b)
            if np.all(np.linalg.norm(centers - p, axis=1) > bound + 0.01):
                nrm = d + 0.7 * _unit(rng, 1)[0]
                pts.append(p), normals.append(nrm / np.linalg.norm(nrm))
                break
    k = len(pts)
    if k == 0:
        z = np.zeros((0, 3))
        return z, z, z, np.zeros(0), np.zeros(0)
    pts, normals = np.array(pts), np.array(normals)
    e1 = np.cross(normals, _unit(rng, k))
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(normals, e1)
    half_length = rng.uniform(0.035, 0.065, k)
    half_width = half_length * rng.uniform(0.4, 0.55, k)
    return pts, e1, e2, half_length, half_width


def randomize_cluster(cluster, poses: list[np.ndarray], rng: np.random.Generator, real_root: str | None = None,
                      mode: str | None = None):
    """The cluster (an :class:`eval.fruit_scenes.FruitCluster`) with extra leaves and a randomised look (``.dr``).

    Fruit, branches, stems and the cameras ``poses`` are kept; ``mode`` forces a light mode.
    """
    p = cluster.prims
    bound = p.radii.max(axis=1)
    lc, e1, e2, hl, hw = extra_leaves(rng, p.centers, bound, cluster.radius, poses)
    prims = Primitives(p.centers, p.radii, p.rotations,
                       np.concatenate([p.leaf_centers, lc]), np.concatenate([p.leaf_e1, e1]),
                       np.concatenate([p.leaf_e2, e2]),
                       np.concatenate([p.leaf_half_length, hl]), np.concatenate([p.leaf_half_width, hw]),
                       p.capsule_p0, p.capsule_p1, p.capsule_radius)
    look, fruit_colors = sample_look(rng, cluster.kinds, mode, real_root)
    n_fruit, n_caps = len(p.centers), len(p.capsule_p0)
    n_branch = n_caps - n_fruit
    capsule_colors = np.stack(
        [hsv_color(rng.uniform(0.04, 0.12), rng.uniform(0.15, 0.6), rng.uniform(0.15, 0.5)) for _ in range(n_branch)]
        + [hsv_color(rng.uniform(0.08, 0.25), rng.uniform(0.3, 0.7), rng.uniform(0.25, 0.55)) for _ in range(n_fruit)]
    ).reshape(-1, 3)
    return dataclasses.replace(cluster, prims=prims, light=look.sun, fruit_colors=fruit_colors,
                               leaf_colors=sample_leaf_colors(rng, len(prims.leaf_centers)),
                               capsule_colors=capsule_colors, dr=look)


# ---------------------------------------------------------------------------------------------- real backgrounds
def pick_free_patch(rng: np.random.Generator, boxes: np.ndarray, width: int, height: int, min_side: float,
                    max_side: float, tries: int = 6, margin: float = 2.0) -> tuple[int, int, int] | None:
    """A square ``(x, y, side)`` (integer pixels, inside the image) that overlaps no box, or None.

    ``boxes`` (K, 4) are COCO ``[x, y, w, h]``; each is grown by ``margin`` pixels and
    rounded outward to whole pixels. The side is drawn in ``[min_side, max_side]``
    (clipped to the image), then shrunk toward ``min_side`` over ``tries`` sizes;
    for a size, the position is uniform over *every* free position (an integral
    image of the blocked pixels), so a small free corner is found when there is one.
    """
    boxes = np.asarray(boxes, float).reshape(-1, 4)
    blocked = np.zeros((height, width), np.int32)
    for x, y, w, h in boxes:
        x0, y0 = max(int(np.floor(x - margin)), 0), max(int(np.floor(y - margin)), 0)
        x1, y1 = min(int(np.ceil(x + w + margin)), width), min(int(np.ceil(y + h + margin)), height)
        if x1 > x0 and y1 > y0:
            blocked[y0:y1, x0:x1] = 1
    ii = np.zeros((height + 1, width + 1), np.int64)
    ii[1:, 1:] = blocked.cumsum(0).cumsum(1)
    top = int(min(max_side, width, height))
    lo = int(np.ceil(min(min_side, top)))
    if top < 1 or lo < 1:
        return None
    first = int(rng.integers(lo, top + 1))
    for t in range(tries):
        side = int(round(first - (first - lo) * t / max(tries - 1, 1)))
        window = ii[side:, side:] - ii[:-side, side:] - ii[side:, :-side] + ii[:-side, :-side]
        ys, xs = np.nonzero(window == 0)
        if len(ys):
            k = int(rng.integers(len(ys)))
            return int(xs[k]), int(ys[k]), side
    return None


@dataclass
class RealImage:
    path: Path
    width: int
    height: int
    boxes: np.ndarray  # (K, 4) COCO [x, y, w, h] of every annotated fruit


class RealPatchBank:
    """Fruit-free patches of the real photos of the *train* splits under ``root`` (``REAL_SETS``)."""

    def __init__(self, root: str | Path):
        root = Path(root)
        self.sets: list[list[RealImage]] = []
        for name in REAL_SETS:
            folder = root / name / "train"
            ann = folder / "annotations.json"
            if not ann.is_file():
                continue
            coco = read_ellipse_coco_set(ann, need_images=True, require_bbox=True, require_ellipse=False)
            boxes = coco.by_image()
            images = [RealImage(folder / "images" / im.file_name, im.width, im.height,
                                np.array([a.bbox for a in boxes[im.id]], float).reshape(-1, 4))
                      for im in sorted(coco.images, key=lambda im: im.file_name)]
            images = [im for im in images if im.path.is_file()]
            if images:
                self.sets.append(images)

    def __bool__(self) -> bool:
        return bool(self.sets)

    def sample(self, rng: np.random.Generator, width: int, height: int) -> np.ndarray | None:
        """A fruit-free patch resized to ``(height, width, 3)`` float32 RGB in [0, 1] (None if none was found)."""
        for _attempt in range(8):
            images = self.sets[int(rng.integers(len(self.sets)))]
            im = images[int(rng.integers(len(images)))]
            short = min(im.width, im.height)
            found = pick_free_patch(rng, im.boxes, im.width, im.height, REAL_PATCH_FRACTION[0] * short,
                                    REAL_PATCH_FRACTION[1] * short, margin=REAL_BOX_MARGIN * short)
            if found is None:
                continue
            x, y, side = found
            bgr = cv2.imread(str(im.path), cv2.IMREAD_COLOR)
            if bgr is None:
                continue
            patch = bgr[y : y + side, x : x + side, ::-1].astype(np.float32) / 255.0
            if np.mean(patch.min(axis=2) > 0.92) > MAX_SKY_FRACTION:  # mostly blown-out sky: try another
                continue
            interp = cv2.INTER_AREA if side > max(width, height) else cv2.INTER_LINEAR
            return cv2.resize(patch, (width, height), interpolation=interp)
        return None


_BANKS: dict[str, RealPatchBank] = {}


def real_patch_bank(root: str | Path | None = None) -> RealPatchBank:
    """The (per-process cached) bank for ``root`` (None: DEFAULT_REAL_ROOT); empty, with one warning, if missing."""
    key = str(DEFAULT_REAL_ROOT if root is None else root)
    if key not in _BANKS:
        bank = RealPatchBank(key)
        if not bank:
            warnings.warn(f"no real photos under {key} ({', '.join(n + '/train' for n in REAL_SETS)}): "
                          "domain-randomised backgrounds fall back to procedural", stacklevel=2)
        _BANKS[key] = bank
    return _BANKS[key]


def background(rng: np.random.Generator, look: SceneLook, height: int, width: int, scale: float) -> np.ndarray:
    """A view's out-of-focus background: a real fruit-free patch or the procedural orchard, tinted by the light."""
    use_real = rng.random() < P_REAL_BACKGROUND
    img = None
    if use_real:
        bank = real_patch_bank(look.real_root)
        if bank:
            img = bank.sample(rng, width, height)
            if img is not None:
                if rng.random() < 0.5:
                    img = img[:, ::-1]
                img = cv2.GaussianBlur(np.ascontiguousarray(img), (0, 0), rng.uniform(0.8, 2.5) * scale)
                img = img * rng.uniform(0.8, 1.2)
    if img is None:
        img = orchard_background(rng, height, width, scale) * look.background_gain.astype(np.float32)
    return np.clip(img, 0.0, 1.0).astype(np.float32)


# ---------------------------------------------------------------------------------------------- shading
def shade_scene(cluster, hits, rng: np.random.Generator, scale: float = 1.0,
                prims: Primitives | None = None) -> np.ndarray:
    """Colour image (H, W, 3) float in [0, 1] of a domain-randomised cluster (``cluster.dr``) from its render buffers.

    Ambient (sky-weighted) + direct light (zero where a shadow ray toward the sun
    hits any primitive of ``prims``, default ``cluster.prims``) + gloss; fruit
    textures as in the module docstring. No camera effects beyond a 0.5 px
    (x ``scale``) softening.
    """
    look: SceneLook = cluster.dr
    prims = cluster.prims if prims is None else prims
    h, w = hits.kind.shape
    img = background(rng, look, h, w, scale)
    normal = hits.normal
    lam = np.einsum("hwi,i->hw", normal, look.sun)
    grain = value_noise(rng, h, w, 48) * 0.05 + rng.standard_normal((h, w)).astype(np.float32) * 0.02

    lit = np.ones((h, w), np.float32)
    if look.shadows:
        hit = hits.kind != 0
        need = hit & ((hits.kind == KIND_LEAF) | (lam > 0))
        if need.any():
            sh = shadowed(hits.point[need], look.sun, prims, hits.kind[need], hits.index[need])
            lit[need] = np.where(sh, 0.0, 1.0)
    ambient = look.ambient_rgb[None, None, :] * (1 - look.sky + look.sky * (0.5 + 0.5 * normal[..., 2:3]))
    view = -hits.ray_dir / np.maximum(np.linalg.norm(hits.ray_dir, axis=-1, keepdims=True), 1e-12)
    half = view + look.sun
    half /= np.maximum(np.linalg.norm(half, axis=-1, keepdims=True), 1e-12)
    n_dot_h = np.clip(np.einsum("hwi,hwi->hw", normal, half), 0, 1)

    sel = hits.kind == KIND_ELLIPSOID
    if sel.any():
        i = hits.index[sel]
        q = hits.local[sel]
        pat = cluster.fruit_pattern[i]
        blotch = np.sin(np.einsum("pkj,pj->pk", pat[:, :, :3] * look.fruit_freq[i, None, None], q)
                        + pat[:, :, 3]).mean(axis=1)
        z = look.fruit_amp[i] * blotch + look.fruit_offset[i]
        fm = look.fruit_mode[i]
        z = np.where(fm == 1, z + 0.6 * np.einsum("pj,pj->p", q, look.blush_dir[i]), z)
        z = np.where(fm == 2, z + 0.8 * q[:, 0], z)
        mix = np.clip(0.5 + 0.8 * z, 0, 1)[:, None]
        base = cluster.fruit_colors[i, 0] * (1 - mix) + cluster.fruit_colors[i, 1] * mix
        sp = look.speckle[i]
        s = np.prod(np.sin(np.einsum("pkj,pj->pk", sp[:, :, :3], q) + sp[:, :, 3]), axis=1)  # in [-1, 1]
        thr = look.speckle_threshold[i]
        spot = (np.clip((s - thr) / (1 - thr), 0, 1) * look.speckle_strength[i])[:, None]
        base = base * (1 - spot) + look.speckle_rgb[i] * spot
        direct = look.sun_rgb * (np.clip(lam[sel], 0, None) * lit[sel])[:, None]
        light = ambient[sel] + direct
        spec = (look.gloss[i] * n_dot_h[sel] ** look.shininess[i] * lit[sel])[:, None] * look.sun_rgb
        img[sel] = base * light * (1 + 0.025 * rng.standard_normal(len(i)) + grain[sel])[:, None] + spec

    sel = hits.kind == KIND_LEAF
    if sel.any():
        i = hits.index[sel]
        x, y = hits.local[sel, 0], hits.local[sel, 1]
        rib = np.exp(-((y / 0.06) ** 2)) * 0.25
        veins = 0.06 * np.cos(14 * (x - np.abs(y)))
        ls = lam[sel]
        through = np.where(ls < 0, 0.55, 1.0)  # lit from behind: light through the leaf
        direct = look.sun_rgb * (np.abs(ls) * through * lit[sel])[:, None]
        color = cluster.leaf_colors[i] * np.where(ls[:, None] < 0, np.array([1.05, 1.15, 0.6]), 1.0)
        spec = (look.leaf_gloss * n_dot_h[sel] ** 20 * lit[sel] * (ls > 0))[:, None] * look.sun_rgb
        img[sel] = color * (ambient[sel] + direct) * (1 + rib + veins + 2 * grain[sel])[:, None] + spec

    sel = hits.kind == KIND_CAPSULE
    if sel.any():
        i = hits.index[sel]
        s_ax, ang = hits.local[sel, 0], hits.local[sel, 1]
        bark = 0.12 * np.sin(120 * s_ax + 3 * np.sin(5 * ang)) + 0.08 * np.sin(40 * s_ax)
        direct = look.sun_rgb * (np.clip(lam[sel], 0, None) * lit[sel])[:, None]
        img[sel] = cluster.capsule_colors[i] * (ambient[sel] + direct) * (1 + bark + 2 * grain[sel])[:, None]

    img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 0.5 * scale)
    return np.clip(img, 0.0, 1.0)
