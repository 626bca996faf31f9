"""CPU (or GPU) speed of the Ellipse R-CNN pipeline as users run it.

``python scripts/bench_detector.py [--config detector/configs/fruit_cpu.json] [--weights FILE]
[--data data/fruit/train/annotations.json] [--iters 5] [--device cpu] [--threads N]``

Prints a table: inference ms per 128x128 image through ``EllipseDetector.predict`` (uint8 RGB in,
mapped-back ellipses out) at batch 1 and batch 8, training images per second at the config's batch
size (augmentation + forward + backward + optimizer step, the loop of ``detector.train``), and the
data-loading share (decode, augment, collate) of a training step. Images come from ``--data`` when
given, else from drawn scenes (coloured ellipses on noise).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch


from detector.augment import AugmentParams, Sample, augment_sample  # noqa: E402
from detector.config import TrainConfig  # noqa: E402
from detector.dataset import EllipseDetectionDataset, image_to_tensor, make_target  # noqa: E402
from detector.inference import EllipseDetector  # noqa: E402
from detector.model import build_model  # noqa: E402
from detector.train import augment_params, read_train_config  # noqa: E402


def drawn_samples(n: int, seed: int = 0) -> list[Sample]:
    """Scenes of 3-6 overlapping coloured ellipses on noise (visible masks by painter's order)."""
    from quadric_slam.iou import rasterize_ellipse

    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        img = rng.normal(90, 15, (128, 128, 3)).clip(0, 255)
        ells = np.column_stack([rng.uniform(20, 108, (k := int(rng.integers(3, 7)), 2)), rng.uniform(12, 22, k),
                                rng.uniform(8, 12, k), rng.uniform(-1.5, 1.5, k)])
        full = np.stack([rasterize_ellipse(e, 128, 128) for e in ells])
        vis = full.copy()
        for j in range(k):
            vis[:j] &= ~full[j]
            img[full[j]] = rng.uniform(120, 255, 3)
        keep = vis.reshape(k, -1).sum(1) > 20
        from detector.augment import boxes_from_masks

        out.append(Sample(img.astype(np.uint8), boxes_from_masks(vis[keep]), ells[keep], vis[keep]))
    return out


def timed(fn, iters: int) -> float:
    fn()  # warm-up
    t0 = time.perf_counter()
    for _ in range(iters):
        fn()
    return (time.perf_counter() - t0) / iters


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(Path(__file__).resolve().parents[1] / "detector/configs/fruit_cpu.json"))
    ap.add_argument("--weights", default=None, help="weights to time (default: random init of --config's model)")
    ap.add_argument("--data", default=None, help="annotations.json to draw images from")
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    cfg: TrainConfig = read_train_config(args.config)
    dev = torch.device(args.device)
    torch.manual_seed(0)
    if args.weights:
        det = EllipseDetector.load(args.weights, dev)
    else:
        det = EllipseDetector(build_model(cfg.model).to(dev).eval(), cfg.model, dev)
    bs = cfg.batch_size
    params = augment_params(cfg) or AugmentParams()
    if args.data:
        ds = EllipseDetectionDataset(args.data, cfg.model.image_size, params, cfg.seed)
        raw = [ds.raw_sample(i) for i in range(min(len(ds), 4 * bs))]
    else:
        raw = drawn_samples(4 * bs)
    images = [s.image for s in raw]

    rows = []
    for b in (1, 8):
        chunk = (images * 8)[:b]
        sec = timed(lambda: det.predict(chunk, batch_size=b), args.iters)
        rows.append((f"inference, batch {b}", f"{1000 * sec / b:.1f} ms/image"))

    model = build_model(cfg.model).to(dev).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4) if cfg.optimizer == "adamw" else \
        torch.optim.SGD(model.parameters(), lr=1e-4, momentum=0.9)
    rng = np.random.default_rng(0)
    state = {"k": 0}

    def load_batch():
        batch = []
        for _ in range(bs):
            s, _ = augment_sample(raw[state["k"] % len(raw)], rng, cfg.model.image_size, params)
            state["k"] += 1
            batch.append((image_to_tensor(s.image).to(dev),
                          {k: v.to(dev) for k, v in make_target(s.boxes, s.ellipses).items()}))
        return batch

    def step():
        batch = load_batch()
        losses = model([b[0] for b in batch], [b[1] for b in batch])
        loss = sum(losses.values())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    sec_load = timed(load_batch, args.iters)
    sec_step = timed(step, args.iters)
    rows.append((f"training, batch {bs}", f"{bs / sec_step:.2f} images/s ({sec_step:.2f} s/iteration)"))
    rows.append(("data loading share", f"{100 * sec_load / sec_step:.1f} % ({1000 * sec_load / bs:.1f} ms/image)"))
    width = max(len(r[0]) for r in rows)
    print(f"device {dev}, {torch.get_num_threads()} threads, model image_size {cfg.model.image_size}, "
          f"config {Path(args.config).name}")
    print(f"{'measure':<{width}}  value")
    print(f"{'-' * width}  {'-' * 40}")
    for name, val in rows:
        print(f"{name:<{width}}  {val}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
