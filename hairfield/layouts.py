"""Where fibers grow: root points, root frames and rest shapes for each `[hair] layout`.

- ``single``: one fiber at `root` along `direction`.
- ``tress``: `count` roots uniformly distributed over an elliptic cross-section
  (semi-axes `cross_section`) perpendicular to `direction` (paper Sec. 4, test case 1),
  placed on a Vogel (sunflower) spiral so the density is uniform without clumps.
- ``scalp``: `count` roots as blue noise on a `region` of the head, along the normal or
  tilted towards `comb_direction` (`hairfield.scalp`; paper Sec. 4, test case 2).
- ``file``: the strands of a groom file, resampled; their shape is the rest shape
  (`hairfield.hairio`).

A curl ``{radius, pitch}`` makes every fiber's rest shape a helix whose axis is
`direction`, with a random phase per fiber. In the Frenet frame (d1 = normal,
d2 = binormal, d3 = tangent) a helix of radius r and rise c = pitch / 2 pi per radian
has constant material curvature/twist

    rest_u = (0, kappa, tau),  kappa = r / (r^2 + c^2),  tau = +-c / (r^2 + c^2)

(+ for a right-handed helix).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from .material import FiberMaterial
from .rod import RodSystem, make_system
from .scene import Hair, Scene

if TYPE_CHECKING:
    from .head import HeadModel

FloatArray = NDArray[np.float64]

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
    head : hairfield.head.HeadModel, optional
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
        from .scalp import scalp_roots

        sr = scalp_roots(head, count, region=hair.region, comb_direction=hair.comb_direction,
                         comb_angle=hair.comb_angle, seed=hair.seed)
        roots = sr.position
        basis = _bases(sr.direction)  # one basis per fiber: the helix axis is the root direction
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


def _bases(direction: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Per-fiber (e1, e2, a), each (F, 3), as `orthonormal_basis` row by row."""
    a = np.asarray(direction, dtype=np.float64)
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    ref = np.where(np.abs(a[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    e1 = ref - np.sum(ref * a, axis=1, keepdims=True) * a
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    return e1, np.cross(a, e1), a


def _file_layout(hair: Hair) -> Layout:
    """Strands of a groom file, resampled; their shape is the rest shape (`hairfield.hairio`)."""
    from .hairio import read, to_layout

    if hair.path is None:
        raise ValueError("layout = 'file' needs hair.path")
    strands = read(hair.path, units=hair.units)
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
        from .head import from_scene

        head = from_scene(scene.head)
    layout = generate(scene.hair, head=head)
    return layout, build_system(layout, material, np.asarray(scene.environment.gravity))
