import numpy as np
import pytest

from hairfield.pipeline.layouts import generate
from hairfield.rod.material import at_humidity
from hairfield.rod.system import make_system
from hairfield.scene import Curl, Hair

from .conftest import vertical_frame


def _fiber(n=20, rest_u=None, length=0.3, gravity=(0, 0, -9.81), frame=None):
    m = at_humidity(0.65)
    return make_system(segments=[n], segment_length=[length / n], root_position=np.zeros((1, 3)),
                       root_frame=(vertical_frame() if frame is None else frame)[None], stiffness=m.stiffness[None],
                       linear_mass=[m.linear_mass], gravity=gravity, rest_u=rest_u)


def test_gradient_matches_finite_differences():
    rng = np.random.default_rng(0)
    n = 15
    s = _fiber(n, rest_u=rng.normal(size=(n, 3)) * 5)
    th = s.rest_theta + rng.normal(size=(n, 3)) * 0.2
    f = s.gravity_forces() + rng.normal(size=(n + 1, 3)) * 1e-5
    e, g, _, _ = s.energy_gradient(th, f)
    fd = np.zeros_like(th)
    eps = 1e-6
    for k in range(n):
        for i in range(3):
            tp, tm = th.copy(), th.copy()
            tp[k, i] += eps
            tm[k, i] -= eps
            fd[k, i] = (s.energy_gradient(tp, f)[0].sum() - s.energy_gradient(tm, f)[0].sum()) / (2 * eps)
    assert np.abs(g - fd).max() < 1e-7 * np.abs(g).max()


def test_inextensible_segments_and_clamped_root():
    rng = np.random.default_rng(1)
    s = _fiber(30)
    nodes, frames = s.positions(rng.normal(size=(30, 3)) * 0.3)
    seg = np.linalg.norm(np.diff(nodes, axis=0), axis=1)
    assert np.allclose(seg, 0.01, rtol=1e-13)
    assert np.allclose(nodes[0], 0)
    assert np.allclose(np.einsum("kij,kil->kjl", frames, frames), np.eye(3), atol=1e-13)
    assert np.allclose(np.linalg.det(frames), 1.0)


def _rest_helix_nodes(segments):
    hair = Hair(layout="single", length=0.2, segments=segments, direction=(0.0, 0.0, -1.0), curl=Curl(0.005, 0.02))
    lay = generate(hair)
    m = at_humidity(0.65)
    s = make_system(segments=lay.segments, segment_length=lay.lengths / lay.segments,
                    root_position=lay.root_position, root_frame=lay.root_frame, stiffness=m.stiffness[None],
                    linear_mass=[m.linear_mass], gravity=[0, 0, 0], rest_u=lay.rest_u)
    return s.positions(s.rest_theta)[0]


def test_rest_helix_is_a_helix_of_the_requested_radius_and_pitch():
    # radius 5 mm, pitch 2 cm; the single fiber has phase 0, so the axis is -z through root - r x
    per_turn = np.hypot(2 * np.pi * 0.005, 0.02)
    errs = []
    for n in (200, 400):
        nodes = _rest_helix_nodes(n)
        axis_point = nodes[0] - 0.005 * np.array([1.0, 0.0, 0.0])
        rho = np.linalg.norm((nodes - axis_point)[:, :2], axis=1)
        assert np.allclose(rho, 0.005, rtol=3e-3)
        assert -nodes[-1, 2] == pytest.approx(0.2 * 0.02 / per_turn, rel=1e-3)
        errs.append(np.abs(rho - 0.005).max())
    # the discrete helix approaches the continuous one at second order
    assert errs[0] / errs[1] == pytest.approx(4.0, rel=0.15)


def test_right_and_left_handed_helices_mirror_each_other():
    def tip(hand):
        lay = generate(Hair(layout="single", length=0.05, segments=100, curl=Curl(0.005, 0.02, hand)))
        m = at_humidity(0.65)
        s = make_system(segments=lay.segments, segment_length=lay.lengths / lay.segments,
                        root_position=lay.root_position, root_frame=lay.root_frame, stiffness=m.stiffness[None],
                        linear_mass=[m.linear_mass], gravity=[0, 0, 0], rest_u=lay.rest_u)
        return s.positions(s.rest_theta)[0][-1]

    r, left = tip("right"), tip("left")
    assert r[0] == pytest.approx(left[0]) and r[2] == pytest.approx(left[2])
    assert r[1] == pytest.approx(-left[1]) and abs(r[1]) > 1e-3


def test_tress_roots_fill_the_ellipse_uniformly():
    lay = generate(Hair(count=2000, cross_section=(0.005, 0.0025)))
    xy = lay.root_position[:, :2]
    inside = (xy[:, 0] / 0.005) ** 2 + (xy[:, 1] / 0.0025) ** 2
    assert inside.max() <= 1.0 + 1e-12
    # uniform by area: the fraction within the half-size ellipse is 1/4
    assert np.mean(inside <= 0.25) == pytest.approx(0.25, abs=0.01)
    frames = lay.root_frame
    assert np.allclose(frames[:, :, 2], [0, 0, -1])  # straight fibers start along the direction
