"""CPU speed of Ellipse R-CNN against a lean Faster R-CNN on the same backbone.

``python -m detector.benchmark [--threads 2] [--iters 10]`` prints, per model, inference
ms/image at batch 1 and batch 8 and training images/s at batch 8 on random 128x128 images with
three objects each.
"""
from __future__ import annotations

import argparse
import json
import time

import torch
from torchvision.models.detection import FasterRCNN

from .config import ModelConfig
from .model import IMAGE_MEAN, IMAGE_STD, build_backbone, build_model, build_rpn


def build_faster_rcnn_reference(config: ModelConfig) -> FasterRCNN:
    """Lean torchvision Faster R-CNN with the same backbone, RPN and box head sizes."""
    backbone, names = build_backbone(config)
    backbone.out_channels = config.fpn_channels
    rpn = build_rpn(config, config.fpn_channels, len(names) + 1)
    model = FasterRCNN(backbone, num_classes=config.num_classes, min_size=config.image_size,
                       max_size=config.image_size, image_mean=IMAGE_MEAN, image_std=IMAGE_STD,
                       rpn_anchor_generator=rpn.anchor_generator, rpn_head=rpn.head,
                       rpn_pre_nms_top_n_train=config.rpn_pre_nms_top_n_train,
                       rpn_post_nms_top_n_train=config.rpn_post_nms_top_n_train,
                       rpn_pre_nms_top_n_test=config.rpn_pre_nms_top_n_test,
                       rpn_post_nms_top_n_test=config.rpn_post_nms_top_n_test,
                       rpn_batch_size_per_image=config.rpn_batch_size_per_image,
                       box_batch_size_per_image=config.box_batch_size_per_image,
                       representation_size=config.representation_size,
                       box_score_thresh=config.score_thresh, box_detections_per_img=config.detections_per_img)
    return model


def _batch(n: int, size: int) -> tuple[list[torch.Tensor], list[dict]]:
    g = torch.Generator().manual_seed(0)
    images = [torch.rand(3, size, size, generator=g) for _ in range(n)]
    targets = []
    for _ in range(n):
        c = torch.rand(3, 2, generator=g) * (size - 40) + 20
        ab = torch.rand(3, 2, generator=g) * 10 + 8
        ab = torch.sort(ab, dim=1, descending=True).values
        ell = torch.cat([c, ab, torch.rand(3, 1, generator=g) * 3 - 1.5], dim=1)
        boxes = torch.cat([c - ab[:, :1], c + ab[:, :1] * 0.6], dim=1)
        targets.append({"boxes": boxes, "labels": torch.ones(3, dtype=torch.int64), "ellipses": ell})
    return images, targets


def measure(model: torch.nn.Module, iters: int, size: int = 128) -> dict:
    res = {}
    model.eval()
    with torch.no_grad():
        for bs in (1, 8):
            images, _ = _batch(bs, size)
            model(images)
            t0 = time.perf_counter()
            for _ in range(iters):
                model(images)
            res[f"infer_ms_per_img_b{bs}"] = (time.perf_counter() - t0) / (iters * bs) * 1000
    model.train()
    opt = torch.optim.SGD(model.parameters(), lr=1e-4, momentum=0.9)
    images, targets = _batch(8, size)
    for i in range(iters + 1):
        if i == 1:
            t0 = time.perf_counter()
        loss = sum(model(images, targets).values())
        opt.zero_grad()
        loss.backward()
        opt.step()
    res["train_img_per_s_b8"] = 8 * iters / (time.perf_counter() - t0)
    return res


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--iters", type=int, default=10)
    p.add_argument("--repeats", type=int, default=3, help="alternate the models this many times, keep the best")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = ModelConfig()
    models = {"ellipse_rcnn": build_model(cfg), "faster_rcnn_reference": build_faster_rcnn_reference(cfg)}
    best: dict[str, dict] = {}
    for _ in range(args.repeats):  # interleaved, so a busy machine hits both alike
        for name, model in models.items():
            r = measure(model, args.iters)
            b = best.setdefault(name, r)
            for k, v in r.items():
                b[k] = max(b[k], v) if k.startswith("train") else min(b[k], v)
    e, f = best["ellipse_rcnn"], best["faster_rcnn_reference"]
    best["ratios"] = {"infer_b1": e["infer_ms_per_img_b1"] / f["infer_ms_per_img_b1"],
                      "infer_b8": e["infer_ms_per_img_b8"] / f["infer_ms_per_img_b8"],
                      "train_slowdown": f["train_img_per_s_b8"] / e["train_img_per_s_b8"]}
    print(json.dumps(best, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
