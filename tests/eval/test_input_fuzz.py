"""Fuzz tests of the exit-2 promise: mutated poses/detections/gt JSON, images, COCO sets, predictions and
weights configs give exit 0 (still valid) or exit 2 with one line, no traceback and nothing written."""
from __future__ import annotations

import random
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from eval import input_fuzz

FUZZ = settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@pytest.fixture(scope="module")
def example(tmp_path_factory) -> Path:
    return input_fuzz._example_scene(tmp_path_factory.mktemp("fuzz") / "scene")


@FUZZ
@given(seed=st.integers(0, 2**32 - 1),
       target=st.sampled_from(["poses.json", "detections.json", "gt.json", "view_001.png"]))
def test_localize_keeps_the_promise(example, tmp_path_factory, seed, target):
    outcome = input_fuzz.localize_case(example, tmp_path_factory.mktemp("w"), target, random.Random(seed))
    assert outcome.ok, outcome


@FUZZ
@given(seed=st.integers(0, 2**32 - 1), target=st.sampled_from(["gt", "pred"]))
def test_eval_metrics_keeps_the_promise(tmp_path_factory, seed, target):
    gt, pred = input_fuzz._metrics_texts()
    outcome = input_fuzz.metrics_case(gt, pred, tmp_path_factory.mktemp("w"), target, random.Random(seed))
    assert outcome.ok, outcome


@settings(max_examples=3, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**32 - 1), target=st.sampled_from(["config", "view_001.png"]))
def test_detector_detect_keeps_the_promise(example, tmp_path_factory, seed, target):
    from detector.inference import DEFAULT_WEIGHTS

    outcome = input_fuzz.detect_case(example, DEFAULT_WEIGHTS, tmp_path_factory.mktemp("w"), target,
                                     random.Random(seed))
    assert outcome.ok, outcome


def test_the_checker_catches_a_broken_promise():
    assert not input_fuzz.check_promise("m", 1, "Traceback (most recent call last):\n  x", None).ok
    assert not input_fuzz.check_promise("m", 2, "line one\nline two", None).ok
    assert input_fuzz.check_promise("m", 2, "localize: error: f: e: bad", None).ok
