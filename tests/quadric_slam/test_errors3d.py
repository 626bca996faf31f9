"""Tests for the 3D error measures (DESIGN.md "Errors in 3D"): symmetries and known angles."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from quadric_slam.ellipsoid import Ellipsoid
from quadric_slam.errors3d import ellipsoid_errors, position_error, rotation_error, shape_kind, size_error

from .strategies import rotations, unit_vectors

SETTINGS = settings(max_examples=40, deadline=None)
PROPER_FLIPS = [np.diag(f) for f in ([1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1])]
TOL = 1e-7  # radians


@st.composite
def triaxial_radii(draw):
    """Radii with every relative gap well over 5 %."""
    r2 = draw(st.floats(0.05, 1.0))
    r1 = r2 * draw(st.floats(1.1, 2.0))
    r0 = r1 * draw(st.floats(1.1, 2.0))
    return np.array([r0, r1, r2])


@SETTINGS
@given(triaxial_radii(), rotations(), st.permutations([0, 1, 2]), st.sampled_from(PROPER_FLIPS))
def test_triaxial_symmetries_give_zero(radii, rot, perm, flip):
    gt = Ellipsoid([0.1, 0.2, 0.3], radii, rot)
    assert shape_kind(radii) == "triaxial"
    assert rotation_error(gt, gt) == pytest.approx(0.0, abs=TOL)
    assert position_error(gt, gt) == 0.0 and size_error(gt, gt) == 0.0
    # permuting the axes together with the radii (fixing handedness), and proper sign flips
    p = np.array(perm)
    rot_p = rot[:, p] @ flip
    if np.linalg.det(rot_p) < 0:
        rot_p[:, 0] = -rot_p[:, 0]
    est = Ellipsoid([0.1, 0.2, 0.3], radii[p], rot_p)
    assert rotation_error(est, gt) == pytest.approx(0.0, abs=TOL)
    assert size_error(est, gt) == pytest.approx(0.0, abs=1e-15)


@SETTINGS
@given(triaxial_radii(), rotations(), unit_vectors(), st.floats(0.0, 40.0))
def test_triaxial_known_angle(radii, rot, axis, degrees):
    gt = Ellipsoid(np.zeros(3), radii, rot)
    est = Ellipsoid(np.zeros(3), radii, Rotation.from_rotvec(np.deg2rad(degrees) * axis).as_matrix() @ rot)
    # flips are symmetries: below 45 deg none gives a smaller angle than the rotation itself
    assert np.rad2deg(rotation_error(est, gt)) == pytest.approx(degrees, abs=1e-6)
    assert rotation_error(gt, est) == pytest.approx(rotation_error(est, gt), abs=1e-9)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_ten_degrees_about_each_axis(axis):
    gt = Ellipsoid(np.zeros(3), [3.0, 2.0, 1.0], np.eye(3))
    vec = np.zeros(3)
    vec[axis] = np.deg2rad(10.0)
    est = Ellipsoid(np.zeros(3), [3.0, 2.0, 1.0], Rotation.from_rotvec(vec).as_matrix())
    assert np.rad2deg(rotation_error(est, gt)) == pytest.approx(10.0, abs=1e-9)
    # 180 deg about an axis is a symmetry
    vec[axis] = np.pi
    assert rotation_error(Ellipsoid(np.zeros(3), [3.0, 2.0, 1.0], Rotation.from_rotvec(vec).as_matrix()),
                          gt) == pytest.approx(0.0, abs=TOL)


@SETTINGS
@given(rotations(), st.floats(0.0, 2 * np.pi), st.booleans(), st.floats(0.0, 60.0))
def test_spheroid_symmetry_and_known_angle(rot, spin, prolate, degrees):
    # symmetry axis = the distinct one (column 2 here)
    radii = np.array([1.0, 1.02, 2.5 if prolate else 0.4])
    gt = Ellipsoid(np.zeros(3), radii, rot)
    assert shape_kind(radii) == "spheroid"
    about_symmetry_axis = Rotation.from_rotvec(spin * rot[:, 2]).as_matrix()
    est = Ellipsoid(np.zeros(3), radii, about_symmetry_axis @ rot)
    assert rotation_error(est, gt) == pytest.approx(0.0, abs=TOL)
    # tilt the symmetry axis by `degrees` (about the first axis): error = degrees (modulo sign, <= 90)
    tilt = Rotation.from_rotvec(np.deg2rad(degrees) * rot[:, 0]).as_matrix()
    est = Ellipsoid(np.zeros(3), radii, tilt @ about_symmetry_axis @ rot)
    assert np.rad2deg(rotation_error(est, gt)) == pytest.approx(degrees, abs=1e-6)
    flipped = Ellipsoid(np.zeros(3), radii, rot @ np.diag([1.0, -1.0, -1.0]))
    assert rotation_error(flipped, gt) == pytest.approx(0.0, abs=TOL)


def test_sphere_rotation_is_none_and_errors_dict():
    gt = Ellipsoid([0, 0, 0], [1.0, 1.02, 0.98], np.eye(3))
    est = Ellipsoid([0.3, 0.4, 0.0], [1.1, 0.9, 1.0], Rotation.from_rotvec([0.3, 0.2, 0.1]).as_matrix())
    assert shape_kind(gt.radii) == "sphere"
    assert rotation_error(est, gt) is None
    errs = ellipsoid_errors(est, gt)
    assert errs["rotation_rad"] is None and errs["shape_kind"] == "sphere"
    assert errs["position_m"] == pytest.approx(0.5)
    # radii paired by sorting: est sorted (1.1, 1.0, 0.9) vs gt (1.02, 1.0, 0.98)
    assert errs["size_frac"] == pytest.approx(np.mean([0.08 / 1.02, 0.0, 0.08 / 0.98]))


def test_shape_kind_thresholds():
    assert shape_kind([1.0, 0.96, 0.5]) == "spheroid"
    assert shape_kind([1.0, 0.94, 0.5]) == "triaxial"
    assert shape_kind([1.0, 0.5, 0.49]) == "spheroid"
    assert shape_kind([1.0, 0.97, 0.96]) == "sphere"
