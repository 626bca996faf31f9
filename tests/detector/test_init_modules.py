"""Pre-training across architectures (``TrainConfig.init_modules``): the backbone and RPN of one
detector start another; the heads stay random; what does not fit is an input error."""
from __future__ import annotations

import json

import pytest
import torch

from detector.baselines import build_detector
from detector.config import ModelConfig, TrainConfig
from detector.train import detector_part, init_from_weights
from detector.weights_io import save_weights
from quadric_slam.errors import InputError

TINY = dict(image_size=64, fpn_channels=16, representation_size=32)


def _saved(tmp_path, config: ModelConfig, seed: int) -> tuple[torch.nn.Module, str]:
    torch.manual_seed(seed)
    model = build_detector(config)
    path = tmp_path / f"src_{config.architecture}.safetensors"
    save_weights(path, model, config)
    return model, str(path)


def _same(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k].float(), sb[k].float()) for k in sa)


@pytest.mark.parametrize("target_arch", ["mask_rcnn_plus", "ellipse_rcnn"])
def test_backbone_and_rpn_come_from_an_ellipse_rcnn_the_heads_stay_random(tmp_path, target_arch):
    src_cfg = ModelConfig(**TINY)
    source, path = _saved(tmp_path, src_cfg, seed=1)
    cfg = ModelConfig(architecture=target_arch, occlusion_head=False, attention=False,
                      concat_ellipse_features=False, **TINY)
    torch.manual_seed(2)
    model = build_detector(cfg)
    heads_before = {k: v.clone() for k, v in model.state_dict().items() if "roi_heads" in k}
    init_from_weights(model, path, cfg, ("backbone", "rpn"))
    for part in ("backbone", "rpn"):
        assert _same(detector_part(model, part), detector_part(source, part))
    heads_after = {k: v for k, v in model.state_dict().items() if "roi_heads" in k}
    assert heads_before and all(torch.equal(heads_before[k], heads_after[k]) for k in heads_before)


def test_whole_model_init_needs_the_same_architecture(tmp_path):
    _, path = _saved(tmp_path, ModelConfig(**TINY), seed=1)
    cfg = ModelConfig(architecture="mask_rcnn_plus", **TINY)
    with pytest.raises(InputError, match="init_modules"):
        init_from_weights(build_detector(cfg), path, cfg)


def test_parts_that_do_not_fit_and_unknown_parts_are_input_errors(tmp_path):
    _, path = _saved(tmp_path, ModelConfig(**TINY), seed=1)
    wider = ModelConfig(**{**TINY, "fpn_channels": 32})
    with pytest.raises(InputError, match="backbone"):
        init_from_weights(build_detector(wider), path, wider, ("backbone",))
    cfg = ModelConfig(**TINY)
    with pytest.raises(InputError, match="unknown part 'heads'"):
        init_from_weights(build_detector(cfg), path, cfg, ("heads",))


def test_init_modules_is_a_list_of_strings_in_the_config():
    cfg = TrainConfig.from_dict({"init_modules": ["backbone", "rpn"]})
    assert cfg.init_modules == ("backbone", "rpn")
    assert json.loads(json.dumps(cfg.to_dict()))["init_modules"] == ["backbone", "rpn"]
    with pytest.raises(ValueError, match="list of strings"):
        TrainConfig.from_dict({"init_modules": [1, 2]})
