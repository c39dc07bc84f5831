"""The icosahedral rotation group I (60 rotations) and its action on the 12 vertices: the
discretisation of SO(3) and S² that the E2PN-style encoder works on.

The group is generated, not tabulated: the closure of a 72° turn about a vertex axis and a
120° turn about a face centre. `VERTEX_PERM[g, i]` is the vertex that rotation g takes
vertex i to (g·v_i = v_perm), so a feature map on the vertices transforms under g by
indexing; `CAYLEY[a, b]` is the index of R_a·R_b.
"""

from __future__ import annotations

import math

import numpy as np

from offline_geometry.common.se3 import axis_angle_to_rotmat

PHI = (1.0 + math.sqrt(5.0)) / 2.0


def icosahedron_vertices() -> np.ndarray:
    """The 12 unit vertices: cyclic permutations of (0, ±1, ±φ)."""
    v = []
    for s1 in (1, -1):
        for s2 in (1, -1):
            v += [(0, s1, s2 * PHI), (s1, s2 * PHI, 0), (s2 * PHI, 0, s1)]
    v = np.array(v, np.float64)
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _key(R: np.ndarray) -> tuple:
    return tuple(np.round(R, 6).ravel())


def icosahedral_group() -> np.ndarray:
    """60×3×3: the rotations that map the icosahedron onto itself; index 0 is the identity."""
    v = icosahedron_vertices()
    # a face: three mutually adjacent vertices (edge length is the smallest distance)
    d = np.linalg.norm(v[:, None] - v[None], axis=2)
    edge = np.min(d[d > 1e-9])
    i = 0
    nb = [j for j in range(12) if abs(d[i, j] - edge) < 1e-9]
    j = nb[0]
    k = next(m for m in nb[1:] if abs(d[j, m] - edge) < 1e-9)
    face = (v[i] + v[j] + v[k]) / 3.0
    gens = [
        axis_angle_to_rotmat(v[0], 2 * math.pi / 5),
        axis_angle_to_rotmat(face, 2 * math.pi / 3),
    ]
    group = {_key(np.eye(3)): np.eye(3)}
    frontier = [np.eye(3)]
    while frontier:
        nxt = []
        for R in frontier:
            for G in gens:
                P = G @ R
                kk = _key(P)
                if kk not in group:
                    group[kk] = P
                    nxt.append(P)
        frontier = nxt
    out = np.array(list(group.values()))
    if len(out) != 60:  # pragma: no cover - a construction error
        raise RuntimeError(f"icosahedral group has {len(out)} elements, expected 60")
    return out


def _index_of(Rs: np.ndarray, R: np.ndarray) -> int:
    return int(np.argmin(np.linalg.norm((Rs - R).reshape(len(Rs), -1), axis=1)))


ROTATIONS = icosahedral_group()
VERTICES = icosahedron_vertices()
VERTEX_PERM = np.array(
    [[int(np.argmax(VERTICES @ (R @ vi))) for vi in VERTICES] for R in ROTATIONS]
)
CAYLEY = np.array([[_index_of(ROTATIONS, Ra @ Rb) for Rb in ROTATIONS] for Ra in ROTATIONS])


def nearest_rotation(R: np.ndarray) -> int:
    """The group element closest to R (Frobenius), e.g. to bin an estimated rotation."""
    return _index_of(ROTATIONS, np.asarray(R, np.float64))
