"""The score calibration: the F1-best threshold over validation splits, moved to 0.5."""
from __future__ import annotations

import math

import numpy as np
import pytest

from eval.score_calibration import THRESHOLDS, best_threshold, logit, main


def test_best_threshold_maximises_the_mean_f1():
    a = np.exp(-((THRESHOLDS - 0.7) ** 2) / 0.01)
    b = np.exp(-((THRESHOLDS - 0.6) ** 2) / 0.01)
    t, mean = best_threshold([a, b])
    assert t == pytest.approx(0.65, abs=0.011) and mean.max() == pytest.approx(mean[np.argmax(mean)])
    assert logit(0.5) == 0 and logit(0.73) == pytest.approx(math.log(0.73 / 0.27))


def test_not_a_results_folder_is_exit_2(tmp_path, capsys):
    from detector.config import ModelConfig
    from detector.model import build_model
    from detector.weights_io import save_weights

    w, _ = save_weights(tmp_path / "w.safetensors", build_model(ModelConfig(image_size=0)), ModelConfig(image_size=0))
    assert main(["--weights", str(w), "--results", str(tmp_path / "nothing")]) == 2
    assert "not a real-photos output folder" in capsys.readouterr().err
