"""Tetrahedral meshes for MuJoCo flex bodies (deformables): a meshed cylinder and its
``<flexcomp>``, the signed volumes and the quality of its elements (an inverted element has
volume <= 0), and the shape of the cylinder once deformed."""

from __future__ import annotations

import numpy as np


def cylinder_mesh(radius: float, length: float, layers: int = 7) -> tuple[np.ndarray, np.ndarray]:
    """A tetrahedral cylinder along y, centred at the origin.

    Each section has 19 points (centre, 6 at radius/2, 12 at radius) and 24 triangles; each
    layer of prisms splits into 3 tets by vertex index so neighbours share faces. Returns
    vertices (N, 3) [m] and tets (M, 4) with positive volume (133 and 432 for 7 layers).
    """
    section = [(0.0, 0.0)]
    for r, n in ((radius / 2, 6), (radius, 12)):
        section += [(r * np.cos(2 * np.pi * k / n), r * np.sin(2 * np.pi * k / n)) for k in range(n)]
    tris = [(0, 1 + k, 1 + (k + 1) % 6) for k in range(6)]
    for k in range(6):
        i0, i1 = 1 + k, 1 + (k + 1) % 6
        o0, o1, o2 = 7 + 2 * k, 7 + (2 * k + 1) % 12, 7 + (2 * k + 2) % 12
        tris += [(i0, o0, o1), (i0, o1, i1), (i1, o1, o2)]
    n2 = len(section)
    verts = np.array([(x, y, z) for y in np.linspace(-length / 2, length / 2, layers)
                      for (x, z) in section])
    tets = []
    for layer in range(layers - 1):
        lo, hi = layer * n2, (layer + 1) * n2
        for tri in tris:
            i, j, k = sorted(tri)
            for tet in ((lo + i, lo + j, lo + k, hi + k), (lo + i, lo + j, hi + j, hi + k),
                        (lo + i, hi + i, hi + j, hi + k)):
                if tet_volumes(verts, np.array([tet]))[0] < 0:
                    tet = (tet[0], tet[2], tet[1], tet[3])
                tets.append(tet)
    return verts, np.array(tets)


def tet_volumes(x: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Signed volumes [m^3] of tets (M, 4) over vertices x (N, 3)."""
    p = x[tets]
    return np.einsum("ij,ij->i", np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), p[:, 3] - p[:, 0]) / 6


def tet_quality(x: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """``6 sqrt(2) V / l_rms^3``: 1 for a regular tet, 0 (or below) for a flat (inverted) one."""
    p = x[tets]
    edges = [p[:, a] - p[:, b] for a, b in ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))]
    l_rms = np.sqrt(sum((e ** 2).sum(1) for e in edges) / 6)
    return 6 * np.sqrt(2) * tet_volumes(x, tets) / l_rms ** 3


def surface_ring(n_verts: int) -> np.ndarray:
    """Indices of :func:`cylinder_mesh`'s outer-ring vertices (12 of each section's 19)."""
    return np.array([i for i in range(n_verts) if i % 19 >= 7])


def cylinder_shape(x: np.ndarray, rest: np.ndarray, tets: np.ndarray) -> dict[str, float]:
    """Shape of a deformed :func:`cylinder_mesh` from its vertices x (N, 3) [m] (rest: the
    undeformed ones).

    The axis is the principal direction; length along it; diameter from the volume
    (D = sqrt(4 V / (pi L))); ovality sqrt(l1 / l2) of the cross-section's second moments
    (surface vertices of the middle 60 %); volume ratio against the undeformed mesh.
    """
    volume = float(tet_volumes(x, tets).sum())
    centre = x.mean(0)
    axis = np.linalg.svd(x - centre, full_matrices=False)[2][0]
    along = (x - centre) @ axis
    length = float(np.ptp(along))
    diameter = float(np.sqrt(4 * volume / (np.pi * length))) if volume > 0 else 0.0
    outer = surface_ring(len(rest))
    ring = outer[np.abs(along[outer]) < 0.3 * length]
    radial = (x[ring] - centre) - np.outer(along[ring], axis)
    moments = np.linalg.eigvalsh(np.cov(radial.T))[1:]  # the cross-section's two
    quality = tet_quality(x, tets)
    return {"length_m": length, "diameter_m": diameter,
            "l_over_d": length / diameter if diameter > 0 else 0.0,
            "ovality": float(np.sqrt(moments[1] / max(moments[0], 1e-12))),
            "volume_ratio": volume / float(tet_volumes(rest, tets).sum()),
            "min_tet_quality": float(quality.min()), "inverted_tets": float((quality <= 0).sum()),
            "top_z_m": float(x[:, 2].max())}


def flexcomp_xml(name: str, points: np.ndarray, tets: np.ndarray, rgb, radius_m: float,
                 mass_kg: float, contact: dict, contype: int, elasticity: str) -> str:
    """An MJCF document with one ``<flexcomp>`` of the tets over ``points`` (N, 3) [m] (no
    self-collision, no edge constraints), ready for ``MjSpec.attach``; ``elasticity``: the
    attributes of its ``<elasticity>``."""
    attrs = " ".join(f'{k}="{" ".join(map(str, np.atleast_1d(v)))}"' for k, v in contact.items())
    point = " ".join(f"{c:.6f}" for c in points.ravel())
    element = " ".join(map(str, tets.ravel()))
    return f"""<mujoco><worldbody>
  <flexcomp name="{name}" type="direct" dim="3" radius="{radius_m}" mass="{mass_kg}"
            rgba="{rgb[0]} {rgb[1]} {rgb[2]} 1" point="{point}" element="{element}">
    <contact {attrs} selfcollide="none" contype="{contype}" conaffinity="{contype}"/>
    <edge equality="false"/>
    <elasticity {elasticity}/>
  </flexcomp></worldbody></mujoco>"""
