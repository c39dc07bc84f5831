"""TSDF fusion (Curless & Levoy 1996; KinectFusion's projective variant), vectorised numpy.

A dense voxel grid over the given bounds holds a truncated signed distance in [−1, 1] (in
units of the truncation distance) and a weight. Each depth frame updates every voxel in
its view: the voxel centre is moved into the camera, projected, the depth at that pixel
read (nearest), and sdf = depth − z_cam; voxels with sdf < −trunc (far behind the surface)
are left alone, the rest get tsdf ← (w·tsdf + min(1, sdf/trunc)) / (w + 1), w ← w + 1
(weights capped at `max_weight`). The surface is the zero level set, extracted by marching
cubes over the voxels that were observed.

Depth is metres, poses are 4×4 camera-to-world (OpenCV camera axes), intrinsics 3×3.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class ReconstructionError(ValueError):
    pass


@dataclass
class Mesh:
    vertices: np.ndarray  # V×3
    faces: np.ndarray  # F×3 int
    normals: np.ndarray | None = None  # V×3

    def __len__(self) -> int:
        return len(self.faces)


def check_pose(pose: np.ndarray, where: str = "pose") -> np.ndarray:
    T = np.asarray(pose, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ReconstructionError(f"{where}: a pose must be a finite 4×4 matrix")
    R = T[:3, :3]
    if abs(np.linalg.det(R) - 1.0) > 1e-3 or np.abs(R @ R.T - np.eye(3)).max() > 1e-3:
        raise ReconstructionError(f"{where}: the rotation part is not a rotation (degenerate)")
    if np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-9:
        raise ReconstructionError(f"{where}: the last row must be 0 0 0 1")
    return T


def frustum_bounds(
    depths: list[np.ndarray], poses: list[np.ndarray], K: np.ndarray, margin: float
) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned bounds of all valid back-projected depth, plus a margin."""
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for d, T in zip(depths, poses):
        v, u = np.nonzero(d > 0)
        if len(u) == 0:
            continue
        step = max(1, len(u) // 5000)
        z = d[v[::step], u[::step]]
        x = (u[::step] - K[0, 2]) * z / K[0, 0]
        y = (v[::step] - K[1, 2]) * z / K[1, 1]
        p = np.stack([x, y, z], 1) @ T[:3, :3].T + T[:3, 3]
        lo, hi = np.minimum(lo, p.min(0)), np.maximum(hi, p.max(0))
    if not np.isfinite(lo).all():
        raise ReconstructionError("no valid depth in any frame: nothing to fuse")
    return lo - margin, hi + margin


class TSDFVolume:
    def __init__(
        self,
        lo: np.ndarray,
        hi: np.ndarray,
        voxel: float,
        trunc: float | None = None,
        max_weight: float = 64.0,
        max_voxels: int = 64_000_000,
    ):
        self.lo = np.asarray(lo, dtype=np.float64)
        self.voxel = float(voxel)
        if self.voxel <= 0:
            raise ReconstructionError("voxel size must be positive")
        self.dims = np.maximum(np.ceil((np.asarray(hi) - self.lo) / voxel).astype(int), 2)
        if int(np.prod(self.dims)) > max_voxels:
            raise ReconstructionError(
                f"{tuple(self.dims)} voxels exceed {max_voxels}: use a larger voxel"
            )
        self.trunc = float(trunc) if trunc else 4.0 * self.voxel
        self.max_weight = max_weight
        self.tsdf = np.ones(tuple(self.dims), np.float32)
        self.weight = np.zeros(tuple(self.dims), np.float32)
        g = [self.lo[i] + (np.arange(self.dims[i]) + 0.5) * voxel for i in range(3)]
        self._axes = g
        self._cache: dict[tuple[int, int], np.ndarray] = {}
        self.frames = 0

    def _centres(self, i0: int, i1: int) -> np.ndarray:
        """Voxel centres of slabs i0..i1 (float32, cached: the same every frame)."""
        key = (i0, i1)
        c = self._cache.get(key)
        if c is None:
            gx, gy, gz = (a.astype(np.float32) for a in self._axes)
            x = np.repeat(gx[i0:i1], len(gy) * len(gz))
            y = np.tile(np.repeat(gy, len(gz)), i1 - i0)
            z = np.tile(gz, (i1 - i0) * len(gy))
            c = self._cache[key] = np.stack([x, y, z], 1)
        return c

    def integrate(self, depth: np.ndarray, K: np.ndarray, pose: np.ndarray) -> int:
        """Fuse one depth frame; returns how many voxels it updated. Only the voxels of
        the slabs whose bounding box meets the camera frustum (up to the frame's farthest
        depth) are visited."""
        T = check_pose(pose)
        d = np.asarray(depth, dtype=np.float32)
        d = np.where(np.isfinite(d), d, 0.0).astype(np.float32)
        if not (d > 0).any():
            return 0
        h, w = d.shape
        R = T[:3, :3]
        Rinv = R.T.astype(np.float32)
        tinv = (-R.T @ T[:3, 3]).astype(np.float32)
        zmax = float(d.max()) + self.trunc
        corners = np.array([[0, 0], [w, 0], [0, h], [w, h]], float)
        rays = np.stack(
            [(corners[:, 0] - K[0, 2]) / K[0, 0], (corners[:, 1] - K[1, 2]) / K[1, 1], np.ones(4)],
            1,
        )
        fr = np.vstack([T[:3, 3], (rays * zmax) @ R.T + T[:3, 3]])
        f_lo, f_hi = fr.min(0), fr.max(0)
        ny, nz = self.dims[1], self.dims[2]
        slab = max(1, int(2_000_000 // (ny * nz)))
        fx, fy, cx, cy = (
            np.float32(K[0, 0]),
            np.float32(K[1, 1]),
            np.float32(K[0, 2]),
            np.float32(K[1, 2]),
        )
        updated = 0
        gx = self._axes[0]
        for i0 in range(0, self.dims[0], slab):
            i1 = min(self.dims[0], i0 + slab)
            if gx[i1 - 1] < f_lo[0] - self.voxel or gx[i0] > f_hi[0] + self.voxel:
                continue
            p = self._centres(i0, i1) @ Rinv.T + tinv
            z = p[:, 2]
            zs = np.where(z > 1e-6, z, np.float32(1.0))
            u = np.rint(p[:, 0] * fx / zs + cx)
            v = np.rint(p[:, 1] * fy / zs + cy)
            inside = (z > 1e-6) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
            idx = np.flatnonzero(inside)
            if not len(idx):
                continue
            dep = d[v[idx].astype(np.int64), u[idx].astype(np.int64)]
            sdf = dep - z[idx]
            ok = (dep > 0) & (sdf >= -self.trunc)
            if not ok.any():
                continue
            sel = idx[ok]
            val = np.minimum(np.float32(1.0), sdf[ok] / np.float32(self.trunc))
            ts = self.tsdf[i0:i1].reshape(-1)
            wt = self.weight[i0:i1].reshape(-1)
            w_old = wt[sel]
            ts[sel] = (ts[sel] * w_old + val) / (w_old + 1.0)
            wt[sel] = np.minimum(w_old + 1.0, self.max_weight)
            updated += len(sel)
        self.frames += 1
        return updated

    def extract(self) -> Mesh:
        return marching_cubes(self.tsdf, self.weight > 0, self.lo, self.voxel)


def marching_cubes(field: np.ndarray, observed: np.ndarray | None, origin, voxel: float) -> Mesh:
    """The zero level set of a sampled signed distance (voxel centres at origin + (i + ½)·
    voxel), restricted to observed voxels. An empty result is an error with the reason."""
    from skimage import measure

    f = np.asarray(field, dtype=np.float32)
    if observed is not None and not observed.any():
        raise ReconstructionError("no voxel was observed: the marching-cubes result is empty")
    if not (f.min() < 0.0 < f.max()):
        raise ReconstructionError(
            f"the field never crosses zero (range {f.min():.3g}..{f.max():.3g}): "
            "the marching-cubes result is empty"
        )
    mask = None
    if observed is not None:
        # Unobserved voxels take the value of the nearest observed one, so the border of
        # what was seen (e.g. the inner edge of the truncation band) makes no false
        # crossing; and a cube counts only when its 8 corners were all observed.
        from scipy import ndimage

        o = observed.astype(bool)
        if not o.all():
            idx = ndimage.distance_transform_edt(~o, return_distances=False, return_indices=True)
            f = f[tuple(idx)]
        if not (f.min() < 0.0 < f.max()):
            raise ReconstructionError(
                "the observed field never crosses zero: the marching-cubes result is empty"
            )
        mask = np.zeros_like(o)
        mask[:-1, :-1, :-1] = (
            o[:-1, :-1, :-1] & o[1:, :-1, :-1] & o[:-1, 1:, :-1] & o[:-1, :-1, 1:]
            & o[1:, 1:, :-1] & o[1:, :-1, 1:] & o[:-1, 1:, 1:] & o[1:, 1:, 1:]
        )  # fmt: skip
    verts, faces, normals, _ = measure.marching_cubes(f, level=0.0, mask=mask)
    if len(faces) == 0:
        raise ReconstructionError("the marching-cubes result is empty")
    verts = np.asarray(origin, dtype=np.float64) + (verts + 0.5) * voxel
    return Mesh(verts, faces.astype(np.int64), -normals)  # outward (skimage: inward)


def mesh_format(path) -> str:
    """'ply' or 'obj' from a mesh path's extension; anything else is refused (the CLIs ask
    before a fit, not after)."""
    from pathlib import Path

    p = Path(path)
    kind = p.suffix.lower().lstrip(".")
    if kind not in ("ply", "obj"):
        raise ReconstructionError(f"{p}: write a .ply or .obj mesh (got {p.suffix or 'none'})")
    return kind


def write_mesh(mesh: Mesh, path) -> str:
    """PLY (binary, with the vertex normals when the mesh has them) or OBJ, by the
    extension, through trimesh (unprocessed: the vertices and faces are written as they
    are, in order, so indices stay valid)."""
    from pathlib import Path

    import trimesh

    p = Path(path)
    kind = mesh_format(p)
    p.parent.mkdir(parents=True, exist_ok=True)
    normals = None if mesh.normals is None else np.asarray(mesh.normals, np.float64)
    tm = trimesh.Trimesh(
        np.asarray(mesh.vertices, np.float64),
        np.asarray(mesh.faces, np.int64),
        vertex_normals=normals,
        process=False,
        validate=False,
    )
    if kind == "ply":
        data = tm.export(file_type="ply", encoding="binary", vertex_normal=normals is not None)
    else:
        data = tm.export(file_type="obj", include_normals=normals is not None)
    with open(p, "wb") as fh:
        fh.write(data if isinstance(data, bytes) else data.encode())
    return str(p)
