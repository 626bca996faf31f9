"""Throughput of the dataset generators: images per second on one core (one worker).

    python scripts/bench_generators.py [--fruit-images 200] [--soe-images 300] [--full DIR]

Renders a small fruit 2D split and a small SOE split with one worker into a
temporary folder (PNG writing and annotation included) and prints images per
second of wall time and of process CPU time (the latter is robust to a shared
machine). ``--full DIR`` also generates the full default sets (fruit: 3,040 +
505 images and the 24-setting 3- and 10-view 3D sets; SOE: 15,000 + 1,500) into
``DIR/fruit`` and ``DIR/soe`` with one worker and prints their wall times.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path


from eval import fruit_scenes, soe  # noqa: E402


def _timed(fn) -> tuple[float, float]:
    w0, c0 = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - w0, time.process_time() - c0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--fruit-images", type=int, default=200)
    p.add_argument("--soe-images", type=int, default=300)
    p.add_argument("--seed", type=int, default=123)
    p.add_argument("--full", type=Path, default=None, help="also generate and time the full default sets here")
    args = p.parse_args(argv)

    with tempfile.TemporaryDirectory() as tmp:
        wall, cpu = _timed(lambda: fruit_scenes.generate_2d_split(Path(tmp) / "fruit", "train", args.fruit_images,
                                                                  args.seed))
        print(f"fruit: {args.fruit_images} images in {wall:.1f} s wall / {cpu:.1f} s CPU: "
              f"{args.fruit_images / wall:.1f} img/s wall, {args.fruit_images / cpu:.1f} img/s per core (CPU)")
        wall, cpu = _timed(lambda: soe.generate_soe_split(Path(tmp) / "soe", "train", args.soe_images, args.seed))
        print(f"SOE:   {args.soe_images} images in {wall:.1f} s wall / {cpu:.1f} s CPU: "
              f"{args.soe_images / wall:.1f} img/s wall, {args.soe_images / cpu:.1f} img/s per core (CPU)")

    if args.full is not None:
        wall, cpu = _timed(lambda: fruit_scenes.main(["--out", str(args.full / "fruit"), "--seed", "0",
                                                      "--workers", "1"]))
        print(f"full fruit set (3040 + 505 images, 24 x (3 + 10)-view 3D settings): {wall / 60:.1f} min wall, "
              f"{cpu / 60:.1f} min CPU")
        wall, cpu = _timed(lambda: soe.main(["--out", str(args.full / "soe"), "--seed", "0", "--workers", "1"]))
        print(f"full SOE set (15000 + 1500 images): {wall / 60:.1f} min wall, {cpu / 60:.1f} min CPU")
    return 0


if __name__ == "__main__":
    sys.exit(main())
