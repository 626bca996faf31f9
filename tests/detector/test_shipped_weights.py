"""The shipped weights load into the models as built today and give the outputs recorded before the
heads were rebuilt from explicit arguments (issue 15): same tensors, same predictions."""
import json
from pathlib import Path

import cv2
import pytest
import torch

from detector.weights_io import build_model_from_weights

ROOT = Path(__file__).resolve().parents[2]
REFERENCE = json.loads((Path(__file__).parent / "fixtures" / "shipped_weights_reference.json").read_text())


@pytest.mark.parametrize("name", ["fruit", "fruit_128px"])
def test_shipped_weights_give_the_recorded_outputs(name):
    model, _, _ = build_model_from_weights(ROOT / "detector" / "weights" / f"{name}.safetensors")
    rgb = cv2.cvtColor(cv2.imread(str(ROOT / REFERENCE["image"])), cv2.COLOR_BGR2RGB)
    with torch.no_grad():
        out = model([torch.from_numpy(rgb).permute(2, 0, 1).float() / 255])[0]
    ref = REFERENCE[name]
    assert set(out) == set(ref)
    for key, value in ref.items():
        expected = torch.tensor(value, dtype=out[key].dtype)
        assert out[key].shape == expected.shape, key
        if key == "labels":
            assert torch.equal(out[key], expected)
        else:  # float noise of the thread count only
            torch.testing.assert_close(out[key], expected, rtol=1e-4, atol=1e-3)
