"""Where fibers grow: root points, root frames and rest shapes for each `[hair] layout`.

- ``single``: one fiber at `root` along `direction`.
- ``tress``: `count` roots uniformly distributed over an elliptic cross-section
  (semi-axes `cross_section`) perpendicular to `direction` (paper Sec. 4, test case 1),
  placed on a Vogel (sunflower) spiral so the density is uniform without clumps.
- ``scalp``: `count` roots as blue noise on a `region` of the head, along the normal or
  tilted towards `comb_direction` (`hairfield.head.scalp`; paper Sec. 4, test case 2).
- ``file``: the strands of a groom file, resampled; their shape is the rest shape
  (`hairfield.io.groom`).

A curl ``{radius, pitch}`` makes every fiber's rest shape a helix whose axis is
`direction`, with a random phase per fiber. In the Frenet frame (d1 = normal,
d2 = binormal, d3 = tangent) a helix of radius r and rise c = pitch / 2 pi per radian
has constant material curvature/twist

    rest_u = (0, kappa, tau),  kappa = r / (r^2 + c^2),  tau = +-c / (r^2 + c^2)

(+ for a right-handed helix).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from hairfield.io.groom import HairFileError, Strands, resample_strands
from hairfield.rod.material import FiberMaterial
from hairfield.rod.system import RodSystem, make_system
from hairfield.scene import Hair, Scene

if TYPE_CHECKING:
    from hairfield.head.model import HeadModel

FloatArray = NDArray[np.float64]



log = logging.getLogger(__name__)


GOLDEN_ANGLE = np.pi * (3.0 - np.sqrt(5.0))


@dataclass(frozen=True)
class Layout:
    """Roots and rest shapes of a set of fibers.

    Attributes
    ----------
    root_position : (F, 3) float64
    root_frame : (F, 3, 3) float64
        Columns (d1, d2, d3); d3 is the root tangent.
    rest_u : (J, 3) float64
        Rest curvature/twist per joint, 1/m (material frame), fibers back to back
        (J = segments.sum()); joint 0 of each fiber is its root half-cell hinge.
    lengths : (F,) float64
    segments : (F,) int64
    """

    root_position: FloatArray
    root_frame: FloatArray
    rest_u: FloatArray
    lengths: FloatArray
    segments: NDArray[np.int64]

    @property
    def n_fibers(self) -> int:
        """Number of fibers."""
        return int(self.lengths.shape[0])


def orthonormal_basis(direction: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """A right-handed basis (e1, e2, a) with a = direction / |direction|.

    e1 is the projection of x (or y when the direction is nearly along x), so a tress
    hanging along -z has e1 = x.
    """
    a = np.asarray(direction, dtype=np.float64)
    a = a / np.linalg.norm(a)
    ref = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = ref - ref.dot(a) * a
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    return e1, e2, a


def vogel_ellipse(count: int, semi_axes: tuple[float, float]) -> FloatArray:
    """(count, 2) points uniformly spread over an ellipse (sunflower spiral)."""
    i = np.arange(count)
    r = np.sqrt((i + 0.5) / count)
    phi = i * GOLDEN_ANGLE
    return np.column_stack([semi_axes[0] * r * np.cos(phi), semi_axes[1] * r * np.sin(phi)])


def helix_frames(
    axis_basis: tuple[FloatArray, FloatArray, FloatArray],
    phase: FloatArray,
    radius: float,
    pitch: float,
    handedness: str = "right",
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Frenet frames at the start of helices with the given phases.

    Returns
    -------
    frames : (F, 3, 3) float64
        Columns (normal, binormal, tangent).
    offsets : (F, 3) float64
        Root point minus the point on the helix axis.
    rest_u : (3,) float64
        (0, kappa, tau), 1/m.
    """
    e1, e2, a = axis_basis
    sigma = 1.0 if handedness == "right" else -1.0
    c = pitch / (2 * np.pi)
    rho2 = radius**2 + c**2
    rho = np.sqrt(rho2)
    cp, sp = np.cos(phase)[:, None], np.sin(phase)[:, None]
    tangent = (radius * sigma * (-sp * e1 + cp * e2) + c * a) / rho
    normal = -(cp * e1 + sp * e2)
    binormal = np.cross(tangent, normal)
    frames = np.stack([normal, binormal, tangent], axis=2)
    offsets = radius * (cp * e1 + sp * e2)
    rest_u = np.array([0.0, radius / rho2, sigma * c / rho2])
    return frames, offsets, rest_u


def generate(hair: Hair, *, head: HeadModel | None = None) -> Layout:
    """Roots, frames and rest shapes for `[hair]` (layouts single, tress, scalp and file).

    Parameters
    ----------
    hair : hairfield.scene.Hair
    head : hairfield.head.model.HeadModel, optional
        The head the ``scalp`` layout grows on (required for it).

    Returns
    -------
    Layout
    """
    if hair.layout == "file":
        return _file_layout(hair)
    rng = np.random.default_rng(hair.seed)
    basis = orthonormal_basis(np.asarray(hair.direction))
    count = 1 if hair.layout == "single" else hair.count
    center = np.asarray(hair.root, dtype=np.float64)
    if hair.layout == "single":
        roots = center[None, :].copy()
    elif hair.layout == "tress":
        e1, e2, _ = basis
        uv = vogel_ellipse(count, hair.cross_section)
        roots = center + uv[:, :1] * e1 + uv[:, 1:] * e2
    elif hair.layout == "scalp":
        if head is None:
            raise ValueError("layout = 'scalp' needs the head (generate(hair, head=...))")
        from hairfield.head.scalp import scalp_roots

        sr = scalp_roots(head, count, region=hair.region, comb_direction=hair.comb_direction,
                         comb_angle=hair.comb_angle, seed=hair.seed)
        roots = sr.position
        basis = fiber_bases(sr.direction)  # one basis per fiber: the helix axis is the root direction
    else:  # pragma: no cover - rejected by the scene parser
        raise NotImplementedError(hair.layout)
    e1, e2, a = basis
    phase = rng.uniform(0.0, 2 * np.pi, size=count) if count > 1 else np.zeros(1)
    if hair.curl is not None:
        frames, _, u = helix_frames(basis, phase, hair.curl.radius, hair.curl.pitch, hair.curl.handedness)
        rest_u = np.tile(u, (count * hair.n_segments, 1))
    else:
        # straight fibers; the roll of the cross-section about the root tangent is random
        cp, sp = np.cos(phase)[:, None], np.sin(phase)[:, None]
        d1 = cp * e1 + sp * e2
        d2 = np.cross(a, d1)
        frames = np.stack([d1, d2, np.broadcast_to(a, (count, 3))], axis=2)
        rest_u = np.zeros((count * hair.n_segments, 3))
    n = hair.n_segments
    return Layout(
        root_position=roots,
        root_frame=frames,
        rest_u=rest_u,
        lengths=np.full(count, hair.length),
        segments=np.full(count, n, dtype=np.int64),
    )


def fiber_bases(direction: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Per-fiber (e1, e2, a), each (F, 3), as `orthonormal_basis` row by row."""
    a = np.asarray(direction, dtype=np.float64)
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    ref = np.where(np.abs(a[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    e1 = ref - np.sum(ref * a, axis=1, keepdims=True) * a
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    return e1, np.cross(a, e1), a


def _file_layout(hair: Hair) -> Layout:
    """Strands of a groom file, resampled; their shape is the rest shape (`hairfield.io.groom`)."""
    from hairfield.io.groom import read
    from hairfield.pipeline.layouts import to_layout

    if hair.path is None:
        raise ValueError("layout = 'file' needs hair.path")
    strands = read(hair.path, units=hair.units, up_axis=hair.up_axis, scale=hair.scale)
    spacing = hair.node_spacing if hair.node_spacing is not None else 1.0 / 300.0
    return to_layout(strands, spacing, segments=hair.segments)


def build_system(layout: Layout, material: FiberMaterial, gravity: FloatArray) -> RodSystem:
    """The RodSystem of a layout with one material for every fiber."""
    nf = layout.n_fibers
    seg = layout.segments
    return make_system(
        segments=seg,
        segment_length=layout.lengths / seg,
        root_position=layout.root_position,
        root_frame=layout.root_frame,
        stiffness=np.tile(material.stiffness, (nf, 1)),
        linear_mass=np.full(nf, material.linear_mass),
        gravity=np.asarray(gravity, dtype=np.float64),
        rest_u=layout.rest_u,
    )


def system_for_scene(
    scene: Scene, material: FiberMaterial, *, head: HeadModel | None = None
) -> tuple[Layout, RodSystem]:
    """Layout and RodSystem of a validated scene (`head`: the scene's head, loaded if needed)."""
    if head is None and scene.hair.layout == "scalp":
        from hairfield.head.model import from_scene

        head = from_scene(scene.head)
    layout = generate(scene.hair, head=head)
    return layout, build_system(layout, material, np.asarray(scene.environment.gravity))


def _perpendicular(t: FloatArray) -> FloatArray:
    """(n, 3) unit vectors perpendicular to unit vectors t (n, 3)."""
    ref = np.where(np.abs(t[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    e = ref - np.sum(ref * t, axis=1, keepdims=True) * t
    return e / np.linalg.norm(e, axis=1, keepdims=True)


def polyline_rest_shape(points: FloatArray) -> tuple[FloatArray, FloatArray, float]:
    """Root frame and per-joint rest curvature of a polyline with equal segments.

    Parameters
    ----------
    points : (n + 1, 3) float64
        Node positions; point 0 is the clamped root. Segments are taken as equal
        (h = the mean chord).

    Returns
    -------
    root_frame : (3, 3) float64
        Columns (d1, d2, d3), d3 along the first segment.
    rest_u : (n, 3) float64
        Rest curvature/twist per joint in the material frame, 1/m; joint 0 (the root
        hinge) is zero since the root frame is the first segment's frame.
    h : float
        Segment length, m.
    """
    p = np.asarray(points, dtype=np.float64)
    d = np.diff(p, axis=0)
    chord = np.linalg.norm(d, axis=1)
    t = d / chord[:, None]
    n = len(t)
    h = float(chord.mean())
    d1 = _perpendicular(t[:1])[0]
    frame = np.column_stack([d1, np.cross(t[0], d1), t[0]])
    root = frame.copy()
    rest_u = np.zeros((n, 3))
    for k in range(1, n):
        a, b = t[k - 1], t[k]
        cr = np.cross(a, b)
        sn = float(np.linalg.norm(cr))
        ang = float(np.arctan2(sn, float(a @ b)))
        if sn > 1e-14:
            axis = cr / sn
        else:
            axis = np.zeros(3)
        w = ang * axis  # world rotation taking a to b (parallel transport)
        rest_u[k] = (frame.T @ w) / h
        frame = _rotate(w) @ frame
    return root, rest_u, h


def _rotate(w: FloatArray) -> FloatArray:
    """Rotation matrix exp([w]x) (Rodrigues)."""
    th = float(np.linalg.norm(w))
    if th < 1e-14:
        return np.eye(3)
    k = w / th
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.asarray(np.eye(3) + np.sin(th) * kx + (1.0 - np.cos(th)) * (kx @ kx), dtype=np.float64)


def to_layout(strands: Strands, spacing: float, *, segments: int | None = None) -> Layout:
    """Make a `hairfield.pipeline.layouts.Layout` whose rest shape is the strands' shape.

    Parameters
    ----------
    strands : Strands
        m; point 0 of each strand is its clamped root.
    spacing : float
        Target node spacing, m.
    segments : int, optional
        Segments per strand instead of the spacing.

    Returns
    -------
    Layout
        Segments and lengths per fiber (they differ between strands).
    """
    from hairfield.pipeline.layouts import Layout

    s = strands.cleaned()
    if s.n_strands == 0:
        raise HairFileError("no usable strands (each needs at least 2 distinct points)")
    res, segs, _ = resample_strands(s, spacing, segments=segments)
    roots = np.empty((s.n_strands, 3))
    frames = np.empty((s.n_strands, 3, 3))
    lengths = np.empty(s.n_strands)
    rest = []
    for i in range(s.n_strands):
        p = res.strand(i)
        frames[i], u, h = polyline_rest_shape(p)
        roots[i] = p[0]
        lengths[i] = h * segs[i]
        rest.append(u)
    return Layout(
        root_position=roots,
        root_frame=frames,
        rest_u=np.concatenate(rest),
        lengths=lengths,
        segments=segs.astype(np.int64),
    )
