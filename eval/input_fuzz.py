"""Hostile-input fuzzing of the three commands (``localize``, ``python -m detector detect``, ``eval metrics``).

Each case takes a valid input file, applies one random mutation (a value replaced by a hostile one, a key
deleted, the text truncated or made non-UTF-8, an image's bytes corrupted or its header enlarged), runs the
command in-process and checks the promise of the README: exit 0 (the mutation left a valid input) or 2
with exactly one line on stderr and no traceback, and with exit 2 nothing written under ``--out``.

``python -m eval fuzz-inputs --cases 200`` runs ``--cases`` mutations per format and prints the counts
(the README's reliability section); the test suite drives the same mutations through hypothesis.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import random
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

#: replacement values for a JSON leaf (raw JSON text, so NaN / huge integers survive)
HOSTILE_VALUES = ("9" * 400, "-" + "7" * 60, str(2**70), "-1", "0", "0.0", "1e308", "-1e308", "NaN", "Infinity",
                  "-Infinity", "null", "true", "false", '""', '"x"', '"../../etc/passwd"', "[]", "{}", "[[[[[[]]]]]]",
                  "[1, 2]", '{"a": 1}', "1" * 5000, "1e-320", "3.5")


@dataclass
class Outcome:
    """One fuzz case: the mutation, the exit code, stderr, and whether the promise held (``why`` if not)."""

    mutation: str
    code: int
    stderr: str
    ok: bool
    why: str = ""


def _paths(obj: Any, prefix: tuple = ()) -> list[tuple]:
    """Every path (tuple of keys / indices) to a node of a parsed JSON document."""
    out = [prefix]
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj[:8]):  # the first few elements of long arrays
            out += _paths(v, prefix + (i,))
    return out


_SENTINEL = "__FUZZ_VALUE__"


def mutate_json_text(text: str, rng: random.Random) -> tuple[str, str]:
    """``(mutated text, description)``: one structural or raw-text mutation of a JSON document."""
    kind = rng.choice(["replace", "replace", "replace", "delete", "duplicate", "truncate", "garbage", "latin1"])
    if kind == "truncate":
        cut = rng.randrange(len(text))
        return text[:cut], f"truncated at {cut}"
    if kind == "garbage":
        at = rng.randrange(len(text))
        return text[:at] + rng.choice(["\x00", "}", "]", ",", '"', "\\", "\u0001"]) + text[at:], f"garbage at {at}"
    if kind == "latin1":
        return text + "\xe9", "non-UTF-8 byte"  # written as latin-1 by the caller
    data = json.loads(text)
    paths = [p for p in _paths(data) if p]
    if not paths:
        return "[]", "top level replaced by []"
    path = rng.choice(paths)
    parent = data
    for key in path[:-1]:
        parent = parent[key]
    last = path[-1]
    where = "/".join(map(str, path))
    if kind == "delete":
        if isinstance(parent, dict):
            del parent[last]
        else:
            parent.pop(last)
        return json.dumps(data), f"deleted {where}"
    if kind == "duplicate" and isinstance(parent, list):
        parent.insert(last, json.loads(json.dumps(parent[last])))
        return json.dumps(data), f"duplicated {where}"
    value = rng.choice(HOSTILE_VALUES)
    parent[last] = _SENTINEL
    return json.dumps(data).replace(json.dumps(_SENTINEL), value, 1), f"{where} = {value[:20]}"


def mutate_image_bytes(data: bytes, rng: random.Random) -> tuple[bytes, str]:
    """``(mutated bytes, description)``: a corrupted, truncated, emptied or enlarged image file."""
    import struct
    import zlib

    kind = rng.choice(["flip", "truncate", "empty", "text", "huge_header", "zero_header"])
    if kind == "flip":
        b = bytearray(data)
        for _ in range(rng.randint(1, 20)):
            b[rng.randrange(8, len(b))] = rng.randrange(256)
        return bytes(b), "bytes flipped"
    if kind == "truncate":
        cut = rng.randrange(1, len(data))
        return data[:cut], f"truncated at {cut}"
    if kind == "empty":
        return b"", "empty file"
    if kind == "text":
        return b"not an image\n", "a text file"
    w, h = (60000, 60000) if kind == "huge_header" else (0, 0)
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    chunk = struct.pack(">I", len(ihdr)) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    return b"\x89PNG\r\n\x1a\n" + chunk + data[33:], f"PNG header says {w}x{h}"


def run_in_process(main: Callable[[list[str]], int], argv: list[str]) -> tuple[int, str]:
    """``(exit code, stderr)`` of a command's ``main(argv)`` (SystemExit counted as its code)."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            code = main(argv)
        except SystemExit as exc:
            code = int(exc.code or 0)
    return int(code or 0), err.getvalue()


def check_promise(mutation: str, code: int, stderr: str, out: Path | None) -> Outcome:
    """The promise: exit 0, or exit 2 with one stderr line, no traceback and nothing under ``out``."""
    lines = [ln for ln in stderr.strip().splitlines() if ln.strip()]
    why = ""
    if "Traceback" in stderr:
        why = "traceback"
    elif code not in (0, 2):
        why = f"exit {code}"
    elif code == 2 and len(lines) != 1:
        why = f"{len(lines)} stderr lines"
    elif code == 2 and out is not None and out.exists() and any(out.iterdir()):
        why = "wrote outputs"
    return Outcome(mutation, code, stderr.strip()[:300], not why, why)


# ----------------------------------------------------------------------------- the three commands' cases


def localize_case(scene: Path, work: Path, target: str, rng: random.Random) -> Outcome:
    """Mutate ``target`` (``poses.json``, ``detections.json``, ``gt.json`` or an image) of a copy of ``scene``
    and run ``localize --detections`` on it."""
    from fusion.localize import main

    d = work / "scene"
    shutil.rmtree(d, ignore_errors=True)
    shutil.copytree(scene, d)
    out = work / "out"
    shutil.rmtree(out, ignore_errors=True)
    if target.endswith(".json"):
        text, what = mutate_json_text((d / target).read_text(), rng)
        (d / target).write_bytes(text.encode("latin-1" if what == "non-UTF-8 byte" else "utf-8", "strict"))
    else:
        data, what = mutate_image_bytes((d / target).read_bytes(), rng)
        (d / target).write_bytes(data)
    argv = ["--views", str(d), "--poses", str(d / "poses.json"), "--detections", str(d / "detections.json"),
            "--gt", str(d / "gt.json"), "--out", str(out), "--quiet"]
    code, err = run_in_process(main, argv)
    return check_promise(f"{target}: {what}", code, err, out)


def metrics_case(gt_text: str, pred_text: str, work: Path, target: str, rng: random.Random) -> Outcome:
    """Mutate the ground truth (``target == "gt"``) or the predictions and run ``eval metrics``."""
    from eval.metrics_cli import main

    texts = {"gt": gt_text, "pred": pred_text}
    text, what = mutate_json_text(texts[target], rng)
    texts[target] = text
    for name, t in texts.items():
        encoding = "latin-1" if what == "non-UTF-8 byte" and name == target else "utf-8"
        (work / f"{name}.json").write_bytes(t.encode(encoding, "strict"))
    out = work / "metrics_out"
    shutil.rmtree(out, ignore_errors=True)
    code, err = run_in_process(main, ["--gt", str(work / "gt.json"), "--pred", str(work / "pred.json"),
                                      "--out", str(out / "m.json")])
    return check_promise(f"{target}.json: {what}", code, err, out)


def detect_case(images: Path, weights: Path, work: Path, target: str, rng: random.Random) -> Outcome:
    """Mutate an image (``target`` its name) or the weights config (``target == "config"``) and run
    ``python -m detector detect``."""
    from detector.__main__ import main

    d = work / "images"
    shutil.rmtree(d, ignore_errors=True)
    shutil.copytree(images, d)
    w = work / "w.safetensors"
    shutil.copy(weights, w)
    shutil.copy(weights.with_suffix(".json"), w.with_suffix(".json"))
    if target == "config":
        text, what = mutate_json_text(w.with_suffix(".json").read_text(), rng)
        w.with_suffix(".json").write_bytes(text.encode("latin-1" if what == "non-UTF-8 byte" else "utf-8", "strict"))
    else:
        data, what = mutate_image_bytes((d / target).read_bytes(), rng)
        (d / target).write_bytes(data)
    out = work / "detect_out"
    shutil.rmtree(out, ignore_errors=True)
    code, err = run_in_process(main, ["detect", "--images", str(d), "--weights", str(w), "--out",
                                      str(out / "dets.json"), "--device", "cpu"])
    return check_promise(f"{target}: {what}", code, err, out)


def _example_scene(folder: Path) -> Path:
    """A small scene with exact detections (3 views around 5 objects, 160 x 120 grey images) for the
    localize and detect cases: :func:`eval.fusion_scenes.make_scene` written by
    :func:`eval.fusion_scenes.write_scene`."""
    from eval.fusion_scenes import make_scene, write_scene

    return write_scene(make_scene(0, n_objects=5, n_views=3, width=160, height=120), folder, images="blank")


def _metrics_texts() -> tuple[str, str]:
    """A small COCO+ellipse set (4 images, 2-3 objects each) and predictions near its ellipses."""
    import numpy as np

    rng = np.random.default_rng(1)
    images, anns, preds = [], [], []
    for iid in range(1, 5):
        images.append({"id": iid, "file_name": f"img_{iid}.png", "width": 128, "height": 128})
        for _ in range(int(rng.integers(2, 4))):
            e = [float(rng.uniform(20, 108)), float(rng.uniform(20, 108)), float(rng.uniform(8, 16)),
                 float(rng.uniform(5, 8)), float(rng.uniform(-1.5, 1.5))]
            anns.append({"id": len(anns) + 1, "image_id": iid, "category_id": 1, "iscrowd": 0,
                         "bbox": [e[0] - e[2], e[1] - e[2], 2 * e[2], 2 * e[2]], "area": 4 * e[2] ** 2, "ellipse": e})
            preds.append({"image_id": iid, "category_id": 1, "score": float(rng.uniform(0.3, 1.0)),
                          "ellipse": [e[0] + 1.0, e[1] - 0.5, e[2] * 1.05, e[3], e[4] + 0.05]})
    gt = {"images": images, "annotations": anns, "categories": [{"id": 1, "name": "fruit"}]}
    return json.dumps(gt), json.dumps(preds)


def run_campaign(cases: int, seed: int = 0, commands: tuple[str, ...] = ("localize", "metrics", "detect"),
                 progress: bool = True) -> dict[str, list[Outcome]]:
    """``cases`` mutations per input format of each command (``detect``'s images: a tenth as many, each
    case loads the model and images are fuzzed through ``localize`` too); returns the outcomes per format."""
    import sys

    from detector.inference import DEFAULT_WEIGHTS

    rng = random.Random(seed)
    results: dict[str, list[Outcome]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        scene = _example_scene(work / "example")
        gt_text, pred_text = _metrics_texts()
        plan: list[tuple[str, Callable[[], Outcome]]] = []
        if "localize" in commands:
            for target in ("poses.json", "detections.json", "gt.json", "view_001.png"):
                plan += [(f"localize {target}", lambda t=target: localize_case(scene, work, t, rng))] * cases
        if "metrics" in commands:
            for target in ("gt", "pred"):
                plan += [(f"eval metrics {target}.json",
                          lambda t=target: metrics_case(gt_text, pred_text, work, t, rng))] * cases
        if "detect" in commands:  # images are the localize cases' format too: fewer here (each loads the model)
            for target, n in (("config", cases), ("view_001.png", max(1, cases // 10))):
                plan += [(f"detector detect {target}",
                          lambda t=target: detect_case(scene, DEFAULT_WEIGHTS, work, t, rng))] * n
        for k, (fmt, case) in enumerate(plan):
            results.setdefault(fmt, []).append(case())
            if progress and (k + 1) % 50 == 0:
                print(f"{k + 1}/{len(plan)} cases", file=sys.stderr)
    return results


def summary_markdown(results: dict[str, list[Outcome]]) -> str:
    """The table: per format, cases run, exit 0, exit 2 (one line), promise broken; then the broken cases."""
    lines = ["| input mutated | cases | exit 0 (still valid) | exit 2, one line | promise broken |",
             "|---|---|---|---|---|"]
    broken = []
    for fmt, outs in results.items():
        bad = [o for o in outs if not o.ok]
        broken += [(fmt, o) for o in bad]
        lines.append(f"| {fmt} | {len(outs)} | {sum(o.ok and o.code == 0 for o in outs)} | "
                     f"{sum(o.ok and o.code == 2 for o in outs)} | {len(bad)} |")
    for fmt, o in broken[:20]:
        lines.append(f"\n- {fmt}: {o.mutation}: {o.why} (exit {o.code}): {o.stderr[:160]}")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m eval fuzz-inputs", description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=200,
                    help="mutations per input format (default 200; detect's images: a tenth)")
    ap.add_argument("--seed", type=int, default=0, help="random seed of the mutations (default 0)")
    ap.add_argument("--commands", default="localize,metrics,detect", help="comma-separated subset")
    ap.add_argument("--out", help="also write the table (Markdown) here")
    args = ap.parse_args(argv)
    results = run_campaign(args.cases, args.seed, tuple(args.commands.split(",")))
    text = summary_markdown(results)
    print(text)
    if args.out:
        from quadric_slam.scene_io import atomic_write_text

        atomic_write_text(args.out, text)
    return 0 if all(o.ok for outs in results.values() for o in outs) else 1
