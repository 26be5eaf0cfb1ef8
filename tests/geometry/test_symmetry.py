"""The symmetry model: BOP annotations -> SymmetrySpec, and BOP's evaluation expansion."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cslpose_cli.bop import ModelInfo
from cslpose_cli.errors import SymmetryError
from cslpose_cli.geometry.rotations import axis_angle_to_matrix
from cslpose_cli.geometry.symmetry import (SymmetrySpec, eval_symmetry_transforms, spec_to_bop, symmetry_from_info)


def _mat(R, t=(0, 0, 0)):
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, t
    return M


def _info(disc=(), cont=()):
    return ModelInfo(100.0, np.zeros(3), np.ones(3), list(disc), list(cont))


def _group(axis, n, center):
    R = axis_angle_to_matrix(np.asarray(axis, float), 2 * np.pi * np.arange(1, n) / n)
    return [_mat(Rk, np.asarray(center, float) - Rk @ np.asarray(center, float)) for Rk in R]


def test_no_symmetry():
    spec = symmetry_from_info(_info())
    assert spec.order == 1 and spec.kind == "none" and np.allclose(spec.center, 0)


@pytest.mark.parametrize("axis", [(0, 0, 1), (0, 1, 0), (1, 0, 0), (1, 2, -0.5)])
@pytest.mark.parametrize("n", [2, 3, 4, 6])
@pytest.mark.parametrize("center", [(0, 0, 0), (-7, 3, 2)])
def test_discrete_any_axis_and_offset(axis, n, center):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    spec = symmetry_from_info(_info(_group(a, n, center)))
    assert spec.order == n and spec.kind == "discrete"
    assert abs(abs(np.dot(spec.axis, a)) - 1) < 1e-9
    c = np.asarray(center, float)
    expected_c = c - np.dot(c, a) * a  # the axis point closest to the origin
    assert np.allclose(spec.center, expected_c, atol=1e-9)
    # The spec's own group reproduces the listed transforms (as a set).
    R, t = spec.transforms()
    listed = _group(a, n, center)
    for M in listed:
        assert min(np.abs(R[k] - M[:3, :3]).max() + np.abs(t[k] - M[:3, 3]).max() for k in range(n)) < 1e-9


def test_tless_25_offset_axis():
    """T-LESS 25/26: 2-fold about z with t = (-14, 0, 0): the axis passes through (-7, 0, 0)."""
    M = _mat(np.diag([-1.0, -1.0, 1.0]), (-14.0, 0.0, 0.0))
    spec = symmetry_from_info(_info([M]))
    assert spec.order == 2 and np.allclose(spec.axis, [0, 0, 1]) and np.allclose(spec.center, [-7, 0, 0])


def test_continuous_with_offset():
    spec = symmetry_from_info(_info(cont=[(np.array([0.0, 0.0, -2.0]), np.array([3.0, 4.0, 5.0]))]))
    assert spec.order == 0 and spec.kind == "continuous"
    assert np.allclose(spec.axis, [0, 0, 1]) and np.allclose(spec.center, [3, 4, 0])


def test_not_closed_group_is_an_error():
    R90 = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    with pytest.raises(SymmetryError, match="not a closed 2-fold group"):
        symmetry_from_info(_info([_mat(R90)]), obj_id=3, path="models_info.json")


def test_rotation_translating_along_axis_is_an_error():
    with pytest.raises(SymmetryError, match="along its own rotation axis"):
        symmetry_from_info(_info([_mat(np.diag([-1.0, -1.0, 1.0]), (0, 0, 5.0))]))


def test_cube_reduces_to_largest_single_axis_subgroup():
    """The 24 rotations of a cube are not cyclic: the 4-fold subgroup about the first listed axis is
    kept, and the rest is named in a note."""
    rots = Rotation.create_group("O").as_matrix()
    rots = [R for R in rots if not np.allclose(R, np.eye(3))]
    # List the rotations about z (those that fix e_z) first: the tie between the three 4-fold
    # axes then goes to z.
    rots.sort(key=lambda R: 0 if abs(R[2, 2] - 1) < 1e-9 else 1)
    spec = symmetry_from_info(_info([_mat(R) for R in rots]))
    assert spec.order == 4 and np.allclose(spec.axis, [0, 0, 1])
    assert spec.notes and "not cyclic" in spec.notes[0]


def test_continuous_plus_discrete_keeps_continuous_with_note():
    flip = _mat(np.diag([1.0, -1.0, -1.0]))
    spec = symmetry_from_info(_info([flip], [(np.array([0.0, 0, 1]), np.zeros(3))]))
    assert spec.order == 0 and spec.notes


@pytest.mark.parametrize("spec", [SymmetrySpec(4, np.array([0, 0, 1.0]), np.zeros(3)),
                                  SymmetrySpec(2, np.array([0, 1.0, 0]), np.array([5.0, 0, 1])),
                                  SymmetrySpec(0, np.array([1.0, 0, 0]), np.array([0.0, 2, 3]))])
def test_spec_to_bop_roundtrip(spec):
    disc, cont = spec_to_bop(spec)
    back = symmetry_from_info(_info(disc, cont))
    assert back.order == spec.order and np.allclose(back.axis, spec.axis) and np.allclose(back.center, spec.center)


def _naive_expansion(info, step=0.01):
    """A direct transcription of the BOP rules, written independently for comparison."""
    disc = [(np.eye(3), np.zeros(3))] + [(M[:3, :3], M[:3, 3]) for M in info.symmetries_discrete]
    cont = []
    for axis, offset in info.symmetries_continuous:
        m = math.ceil(math.pi / step)
        for i in range(m):
            R = Rotation.from_rotvec(np.asarray(axis) / np.linalg.norm(axis) * (2 * math.pi * i / m)).as_matrix()
            cont.append((R, offset - R @ offset))
    if not cont:
        return disc
    return [(Rc @ Rd, Rc @ td + tc) for (Rd, td) in disc for (Rc, tc) in cont]


@pytest.mark.parametrize("info", [
    _info(),
    _info(_group([0, 0, 1], 4, [0, 0, 0])),
    _info(_group([0, 0, 1], 2, [-7, 0, 0])),
    _info(cont=[(np.array([0.0, 0, 1]), np.array([1.0, 2, 0]))]),
    _info([_mat(np.diag([1.0, -1.0, -1.0]))], [(np.array([0.0, 0, 1]), np.zeros(3))]),
])
def test_eval_expansion_matches_bop_rules(info):
    R, t = eval_symmetry_transforms(info)
    ref = _naive_expansion(info)
    assert len(R) == len(ref)
    for k, (Rr, tr) in enumerate(ref):
        assert np.allclose(R[k], Rr, atol=1e-12) and np.allclose(t[k], tr, atol=1e-9)
    if info.symmetries_continuous:
        assert len(R) == 315 * (1 + len(info.symmetries_discrete))
