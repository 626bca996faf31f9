"""Weights files: ``NAME.safetensors`` (the tensors) + ``NAME.json`` (the model config), never a pickle.

``NAME.json`` is ``{"format": "ellipse-rcnn-weights", "version": 1, "model":
ModelConfig.to_dict(), "metadata": {...}}``; the metadata holds where the
weights came from (training set, iterations, metrics ...). Both files are written
atomically. Loading validates everything and raises
:class:`quadric_slam.errors.InputError` naming the file: a missing file, a file
that is not safetensors, a missing or invalid JSON config, tensors that do not
match the model the config builds (missing, unexpected, wrong shapes) or
non-finite values.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import torch

from quadric_slam.errors import InputError
from quadric_slam.scene_io import atomic_write_bytes, atomic_write_json

from .config import ModelConfig, TrainConfig

WEIGHTS_FORMAT = "ellipse-rcnn-weights"
WEIGHTS_VERSION = 1


def config_path_for(weights_path: str | Path) -> Path:
    """The JSON config beside a weights file: ``model.safetensors`` -> ``model.json``."""
    return Path(weights_path).with_suffix(".json")


def _unwrap(model: torch.nn.Module) -> torch.nn.Module:
    return model.module if hasattr(model, "module") else model


def save_weights(path: str | Path, model: torch.nn.Module | dict, config: ModelConfig,
                 metadata: dict | None = None) -> tuple[Path, Path]:
    """Write ``path`` (safetensors) and its JSON config; returns both paths."""
    from safetensors.torch import save

    path = Path(path)
    state = model if isinstance(model, dict) else _unwrap(model).state_dict()
    tensors = {k: v.detach().to("cpu").contiguous().clone() for k, v in state.items()}
    atomic_write_bytes(path, save(tensors, metadata={"format": "pt", "config": "see " + config_path_for(path).name}))
    cfg_path = config_path_for(path)
    atomic_write_json(cfg_path, {"format": WEIGHTS_FORMAT, "version": WEIGHTS_VERSION,
                                 "model": config.to_dict(), "metadata": metadata or {}})
    return path, cfg_path


@dataclass
class LoadedWeights:
    state_dict: dict[str, torch.Tensor]
    config: ModelConfig
    metadata: dict
    path: Path


def read_weights_config(path: str | Path) -> tuple[ModelConfig, dict]:
    """Read and validate the JSON config beside ``path``."""
    cfg_path = config_path_for(path)
    file = str(cfg_path)
    if not cfg_path.is_file():
        raise InputError(file, None, None, f"missing: the model config JSON of {Path(path).name} must sit beside it")
    try:
        data = json.loads(cfg_path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(file, None, None, f"not valid JSON ({exc})") from None
    except (ValueError, RecursionError) as exc:  # an integer past Python's 4300-digit limit, nesting too deep
        raise InputError(file, None, None, f"not valid JSON ({str(exc).splitlines()[0][:100]})") from None
    if not isinstance(data, dict) or data.get("format") != WEIGHTS_FORMAT:
        raise InputError(file, None, "format", f"expected \"{WEIGHTS_FORMAT}\" (not an Ellipse R-CNN weights config)")
    if data.get("version") != WEIGHTS_VERSION:
        raise InputError(file, None, "version",
                         f"unsupported version {data.get('version')!r} (expected {WEIGHTS_VERSION})")
    if not isinstance(data.get("model"), dict):
        raise InputError(file, None, "model", "missing or not an object")
    try:
        config = ModelConfig.from_dict(data["model"])
    except (TypeError, ValueError) as exc:
        raise InputError(file, None, "model", str(exc)) from None
    meta = data.get("metadata", {})
    if not isinstance(meta, dict):
        raise InputError(file, None, "metadata", "expected an object")
    return config, meta


def load_weights(path: str | Path) -> LoadedWeights:
    """Read a weights file and its config (tensors not yet checked against a model)."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(path)
    file = str(path)
    if not path.is_file():
        raise InputError(file, None, None, "no such weights file")
    config, meta = read_weights_config(path)
    try:
        state = load_file(str(path), device="cpu")
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise InputError(file, None, None, f"not a readable safetensors file ({exc})") from None
    bad = [k for k, v in state.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:
        raise InputError(file, None, "tensors", f"non-finite values in {bad[:5]}")
    return LoadedWeights(state, config, meta, path)


def load_state_into(model: torch.nn.Module, weights: LoadedWeights) -> None:
    """Copy the tensors into ``model`` strictly; :class:`InputError` listing every mismatch."""
    target = _unwrap(model).state_dict()
    missing = sorted(set(target) - set(weights.state_dict))
    unexpected = sorted(set(weights.state_dict) - set(target))
    shapes = [f"{k} {tuple(weights.state_dict[k].shape)} (model {tuple(v.shape)})"
              for k, v in target.items() if k in weights.state_dict and weights.state_dict[k].shape != v.shape]
    if missing or unexpected or shapes:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing (e.g. {missing[:3]})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected (e.g. {unexpected[:3]})")
        if shapes:
            parts.append(f"wrong shapes: {shapes[:3]}")
        raise InputError(str(weights.path), None, "tensors",
                         "do not match the model its config describes: " + "; ".join(parts))
    _unwrap(model).load_state_dict(weights.state_dict, strict=True)


def weights_from_checkpoint(path: str | Path) -> LoadedWeights:
    """The model of a training checkpoint (``RUN_DIR/checkpoint.pt``, also of an unfinished or
    interrupted run) as weights, with its training config and iteration in the metadata."""
    from .train import load_checkpoint

    ckpt = load_checkpoint(Path(path))
    try:
        train_cfg = TrainConfig.from_dict(ckpt["train_config"])
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(str(path), None, "train_config", f"not a valid training config ({exc})") from None
    meta = {"iterations": int(ckpt.get("iteration", 0)), "total_iters": int(ckpt.get("total_iters", 0)),
            "train_config": train_cfg.to_dict(), "from_checkpoint": Path(path).name}
    return LoadedWeights(dict(ckpt["model"]), train_cfg.model, meta, Path(path))


def export_weights(src: str | Path, dst: str | Path, fp16: bool = False) -> tuple[Path, Path]:
    """Copy a weights file (and its config), or the model of a training checkpoint (``.pt``), to
    ``dst``, with its floating-point tensors in float16
    when ``fp16`` (half the size; loading casts them back to the model's float32). Refuses a
    tensor that float16 cannot hold (a value over 65504)."""
    weights = weights_from_checkpoint(src) if Path(src).suffix == ".pt" else load_weights(src)
    state = dict(weights.state_dict)
    if fp16:
        for k, v in state.items():
            if v.is_floating_point():
                h = v.to(torch.float16)
                if not bool(torch.isfinite(h).all()):
                    raise InputError(str(src), None, "tensors", f"{k} has values beyond float16's range")
                state[k] = h
    meta = {**weights.metadata, "exported_from": Path(src).name, "dtype": "float16" if fp16 else "as trained"}
    return save_weights(dst, state, weights.config, meta)


def build_model_from_weights(path: str | Path, device: str | torch.device = "cpu"):
    """``(model in eval mode on device, ModelConfig, metadata)`` from a weights file.

    Builds whichever ``config.architecture`` the weights were trained as (Ellipse R-CNN or a baseline).
    """
    from .build import build_detector

    weights = load_weights(path)
    try:
        model = build_detector(weights.config)
    except (TypeError, ValueError) as exc:  # an architecture the config's fields cannot make (e.g. anchors per level)
        raise InputError(str(config_path_for(path)), None, "model", str(exc).splitlines()[0]) from None
    load_state_into(model, weights)
    return model.to(device).eval(), weights.config, weights.metadata
