"""Average the weights of models fine-tuned from one another (a "model soup", Wortsman et al. 2022).

    .venv/bin/python scripts/average_weights.py A.safetensors B.safetensors [...] --out SOUP.safetensors
        [--mix 0.5,0.5] [--fp16]

Every input must be the same architecture (the same tensors and shapes); the floating-point tensors are
averaged with the ``--mix`` weights (default: equal), integer buffers (BatchNorm's batch counters) are
taken from the first input. The output takes the first input's JSON config (so its score calibration
and inference settings: recalibrate with ``python -m eval calibrate-scores`` when the soup's scores
differ) and records the inputs and the mix in its metadata.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from detector.weights_io import load_weights, save_weights  # noqa: E402
from quadric_slam.errors import InputError, run_command  # noqa: E402


def average_state_dicts(states: list[dict[str, torch.Tensor]], mix: list[float]) -> dict[str, torch.Tensor]:
    """The ``mix``-weighted mean of the floating-point tensors (float32), the first state's other tensors."""
    out = {}
    for k, v in states[0].items():
        if v.is_floating_point():
            out[k] = sum(w * s[k].to(torch.float32) for w, s in zip(mix, states))
        else:
            out[k] = v.clone()
    return out


def run(args: argparse.Namespace) -> int:
    mix = [1.0 / len(args.weights)] * len(args.weights) if args.mix is None else args.mix
    if len(mix) != len(args.weights) or any(w < 0 for w in mix) or abs(sum(mix) - 1.0) > 1e-6:
        raise InputError("--mix", None, None, f"needs {len(args.weights)} non-negative weights summing to 1, "
                         f"got {args.mix}")
    loaded = [load_weights(p) for p in args.weights]
    first = loaded[0]
    for w in loaded[1:]:
        if set(w.state_dict) != set(first.state_dict) or any(
                w.state_dict[k].shape != v.shape for k, v in first.state_dict.items()):
            raise InputError(str(w.path), None, "tensors", f"not the same model as {first.path}")
    state = average_state_dicts([w.state_dict for w in loaded], mix)
    if args.fp16:
        state = {k: v.to(torch.float16) if v.is_floating_point() else v for k, v in state.items()}
    meta = {**first.metadata, "soup": {"inputs": [str(p) for p in args.weights], "mix": mix,
                                      "command": "python scripts/average_weights.py " + " ".join(sys.argv[1:])},
            "dtype": "float16" if args.fp16 else "float32"}
    save_weights(args.out, state, first.config, meta)
    print(f"wrote {args.out} (mean of {len(loaded)} models, mix {mix})")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("weights", nargs="+", help="weights files (.safetensors with their .json)")
    p.add_argument("--out", required=True)
    p.add_argument("--mix", type=lambda s: [float(x) for x in s.split(",")], default=None,
                   help="comma-separated weights, one per input, summing to 1 (default equal)")
    p.add_argument("--fp16", action="store_true", help="store the average as float16")
    args = p.parse_args(argv)
    return run_command("average_weights", lambda: run(args), error_prefix="average_weights: error: ")


if __name__ == "__main__":
    raise SystemExit(main())
