"""Point clouds and RGB-D frames in, with one clear error for every kind of bad input.

`read_cloud(path)` reads PLY (ascii, binary little/big endian), PCD (ascii, binary) and NPY
(N×3, or N×6 with normals) into a `Cloud` in the file's units. `read_rgbd(prefix)` reads a
7-Scenes frame (`frame-NNNNNN.color.jpg`, `.depth.png` in mm, `.pose.txt` camera-to-world)
with its intrinsics. `check_cloud` refuses what no registration can use: no points, a
single point, non-finite coordinates, a degenerate (collinear) extent.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


class GeometryInputError(ValueError):
    """Input that cannot be registered or reconstructed, with the reason."""


@dataclass
class Cloud:
    points: np.ndarray  # N×3 float64
    normals: np.ndarray | None = None  # N×3, unit
    colors: np.ndarray | None = None  # N×3 in [0, 1]
    source: str = ""

    def __len__(self) -> int:
        return len(self.points)


_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}


def _read_ply(path: Path) -> Cloud:
    raw = path.read_bytes()
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise GeometryInputError(f"{path}: not a PLY file (no 'ply' magic or header end)")
    header = raw[:end].decode("ascii", "replace").splitlines()
    body = raw[raw.index(b"\n", end) + 1 :]
    fmt, elements, cur = None, [], None
    for line in header:
        w = line.split()
        if not w:
            continue
        if w[0] == "format":
            fmt = w[1]
        elif w[0] == "element":
            cur = [w[1], int(w[2]), []]
            elements.append(cur)
        elif w[0] == "property" and cur is not None:
            if w[1] == "list":
                cur[2].append((w[4], "list", w[2], w[3]))
            else:
                if w[1] not in _PLY_TYPES:
                    raise GeometryInputError(f"{path}: unknown PLY property type {w[1]!r}")
                cur[2].append((w[2], _PLY_TYPES[w[1]]))
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise GeometryInputError(f"{path}: unsupported PLY format {fmt!r}")
    vert = next((e for e in elements if e[0] == "vertex"), None)
    if vert is None:
        raise GeometryInputError(f"{path}: PLY has no vertex element")
    if any(p[1] == "list" for p in vert[2]):
        raise GeometryInputError(f"{path}: list properties on vertices are not supported")
    names = [p[0] for p in vert[2]]
    n = vert[1]
    if fmt == "ascii":
        lines = body.decode("ascii", "replace").split("\n")
        # vertices come first in every PLY we read (faces after them are ignored)
        skip = 0
        for e in elements:
            if e[0] == "vertex":
                break
            skip += e[1]
        rows = [r.split()[: len(names)] for r in lines[skip : skip + n]]
        short = next((i for i, r in enumerate(rows) if len(r) < len(names)), len(rows))
        if short < n:
            raise GeometryInputError(
                f"{path}: truncated ASCII PLY: the header declares {n} vertices of "
                f"{len(names)} values, vertex {short} is missing or short"
            )
        try:
            arr = np.array(rows, dtype=np.float64)
        except ValueError as e:
            raise GeometryInputError(f"{path}: bad ASCII vertex data ({e})") from None
        cols = {nm: arr[:, i] for i, nm in enumerate(names)}
    else:
        if elements[0][0] != "vertex":
            raise GeometryInputError(f"{path}: binary PLY with elements before the vertices")
        order = "<" if fmt == "binary_little_endian" else ">"
        dt = np.dtype([(p[0], order + p[1]) for p in vert[2]])
        if len(body) < n * dt.itemsize:
            raise GeometryInputError(
                f"{path}: truncated ({len(body)} bytes of vertex data, {n * dt.itemsize} needed)"
            )
        rec = np.frombuffer(body, dt, count=n)
        cols = {nm: rec[nm].astype(np.float64) for nm in names}
    return _cloud_from_columns(cols, str(path))


def _cloud_from_columns(cols: dict[str, np.ndarray], source: str) -> Cloud:
    if not all(k in cols for k in "xyz"):
        raise GeometryInputError(f"{source}: no x, y, z coordinates")
    pts = np.stack([cols["x"], cols["y"], cols["z"]], 1)
    nrm = None
    if all(k in cols for k in ("nx", "ny", "nz")):
        nrm = np.stack([cols["nx"], cols["ny"], cols["nz"]], 1)
    col = None
    if all(k in cols for k in ("red", "green", "blue")):
        col = np.stack([cols["red"], cols["green"], cols["blue"]], 1) / 255.0
    return Cloud(pts, nrm, col, source)


def _read_pcd(path: Path) -> Cloud:
    raw = path.read_bytes()
    fields, sizes, types, counts, n, data_kind, off = [], [], [], [], 0, None, 0
    for line in raw.split(b"\n"):
        off += len(line) + 1
        w = line.decode("ascii", "replace").split()
        if not w or w[0].startswith("#"):
            continue
        key = w[0].upper()
        if key == "FIELDS":
            fields = w[1:]
        elif key == "SIZE":
            sizes = [int(v) for v in w[1:]]
        elif key == "TYPE":
            types = w[1:]
        elif key == "COUNT":
            counts = [int(v) for v in w[1:]]
        elif key == "POINTS":
            n = int(w[1])
        elif key == "DATA":
            data_kind = w[1]
            break
    if not fields or data_kind is None:
        raise GeometryInputError(f"{path}: not a PCD file (no FIELDS/DATA header)")
    counts = counts or [1] * len(fields)
    body = raw[off:]
    if data_kind == "ascii":
        try:
            arr = np.loadtxt(body.decode("ascii").splitlines(), ndmin=2)
        except ValueError as e:
            raise GeometryInputError(f"{path}: bad ASCII PCD data ({e})") from None
    elif data_kind == "binary":
        kinds = {"F": "f", "I": "i", "U": "u"}
        dt = np.dtype(
            [(f, f"<{kinds[t]}{s}", (c,)) for f, s, t, c in zip(fields, sizes, types, counts)]
        )
        if len(body) < n * dt.itemsize:
            raise GeometryInputError(f"{path}: truncated binary PCD")
        rec = np.frombuffer(body, dt, count=n)
        arr = np.concatenate([rec[f].reshape(n, -1).astype(np.float64) for f in fields], 1)
    else:
        raise GeometryInputError(f"{path}: PCD DATA {data_kind!r} is not supported")
    names = [f"{f}{i}" if c > 1 else f for f, c in zip(fields, counts) for i in range(c)]
    if arr.shape[1] != len(names):
        raise GeometryInputError(f"{path}: PCD rows do not match its FIELDS")
    cols = {
        "nx"
        if k == "normal_x"
        else "ny"
        if k == "normal_y"
        else "nz"
        if k == "normal_z"
        else k: arr[:, i]
        for i, k in enumerate(names)
    }
    return _cloud_from_columns(cols, str(path))


def read_cloud(path: str | Path) -> Cloud:
    p = Path(path)
    if not p.exists():
        raise GeometryInputError(f"{p}: no such file")
    suf = p.suffix.lower()
    if suf == ".ply":
        c = _read_ply(p)
    elif suf == ".pcd":
        c = _read_pcd(p)
    elif suf == ".npy":
        a = np.load(p, allow_pickle=False)
        if a.ndim != 2 or a.shape[1] not in (3, 6):
            raise GeometryInputError(f"{p}: expected an N×3 or N×6 array, got {a.shape}")
        a = a.astype(np.float64)
        c = Cloud(a[:, :3], a[:, 3:6] if a.shape[1] == 6 else None, None, str(p))
    else:
        raise GeometryInputError(f"{p}: unknown point-cloud format {suf!r} (PLY, PCD, NPY)")
    return check_cloud(c)


def check_cloud(c: Cloud, min_points: int = 3) -> Cloud:
    """Refuse clouds no registration can use; drop nothing silently."""
    pts = np.asarray(c.points, np.float64)
    where = c.source or "cloud"
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise GeometryInputError(f"{where}: points must be N×3, got {pts.shape}")
    if len(pts) == 0:
        raise GeometryInputError(f"{where}: the cloud is empty")
    if len(pts) < min_points:
        raise GeometryInputError(
            f"{where}: {len(pts)} point(s); registration needs at least {min_points}"
        )
    bad = ~np.isfinite(pts).all(1)
    if bad.any():
        raise GeometryInputError(
            f"{where}: {int(bad.sum())} point(s) with NaN or inf coordinates (remove them first)"
        )
    ext = np.linalg.svd(pts - pts.mean(0), compute_uv=False)
    if ext[1] <= 1e-9 * max(ext[0], 1e-30):
        raise GeometryInputError(f"{where}: the points are collinear or coincident")
    c.points = pts
    return c


@dataclass
class RgbdFrame:
    color: np.ndarray  # H×W×3 uint8 RGB
    depth_m: np.ndarray  # H×W float, 0 = invalid
    K: np.ndarray  # 3×3
    pose: np.ndarray | None  # 4×4 camera-to-world
    source: str = ""


def read_rgbd(prefix: str | Path, intrinsics: str | Path | None = None) -> RgbdFrame:
    """A 7-Scenes-style frame: PREFIX.color.jpg/png, PREFIX.depth.png (16-bit mm),
    PREFIX.pose.txt (optional); intrinsics from camera-intrinsics.txt beside it."""
    import cv2

    pre = Path(prefix)
    col_p = color_path(pre)
    dep_p = pre.with_name(pre.name + ".depth.png")
    if col_p is None or not dep_p.exists():
        raise GeometryInputError(f"{pre}: no .color.jpg/.png and .depth.png frame there")
    bgr = cv2.imread(str(col_p), cv2.IMREAD_COLOR)
    if bgr is None:
        raise GeometryInputError(f"{pre}: unreadable colour or depth image")
    d = read_depth_png(dep_p)
    K, pose = read_intrinsics_pose(pre, intrinsics)
    return RgbdFrame(bgr[..., ::-1].copy(), d, K, pose, str(pre))


def color_path(prefix: str | Path) -> Path | None:
    """PREFIX.color.jpg or PREFIX.color.png, whichever exists (None if neither)."""
    pre = Path(prefix)
    return next(
        (pre.with_name(pre.name + s) for s in (".color.jpg", ".color.png")
         if pre.with_name(pre.name + s).exists()),
        None,
    )  # fmt: skip


def read_depth_png(path: str | Path) -> np.ndarray:
    """A 16-bit millimetre depth PNG as metres (0 and 65535 = invalid → 0)."""
    import cv2

    dep = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if dep is None:
        raise GeometryInputError(f"{path}: unreadable colour or depth image")
    if dep.dtype != np.uint16:
        raise GeometryInputError(f"{path}: depth must be 16-bit millimetres, got {dep.dtype}")
    d = dep.astype(np.float64) / 1000.0
    d[dep == 65535] = 0.0
    return d


def read_intrinsics_pose(
    prefix: str | Path, intrinsics: str | Path | None = None
) -> tuple[np.ndarray, np.ndarray | None]:
    """K from camera-intrinsics.txt beside the frame (or `intrinsics`), and PREFIX.pose.txt
    (camera-to-world) when it exists."""
    pre = Path(prefix)
    kp = Path(intrinsics) if intrinsics else pre.parent / "camera-intrinsics.txt"
    if not kp.exists():
        raise GeometryInputError(f"{kp}: no camera intrinsics")
    K = np.loadtxt(kp)
    pose_p = pre.with_name(pre.name + ".pose.txt")
    pose = np.loadtxt(pose_p) if pose_p.exists() else None
    return K, pose


def scale_intrinsics(K: np.ndarray, s: float) -> np.ndarray:
    """K of a map resized by `s` with cv2.INTER_NEAREST, as the depth maps here are: pixel
    i of the result is source pixel floor(i/s), so fx, fy, cx and cy all scale by s (within
    0.1 px of the exact mapping for the factors used here, 1/4 and 0.3)."""
    k = np.array(K, dtype=np.float64)
    k[:2] *= s
    return k


def backproject(depth_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """H×W×3 camera-frame points (OpenCV camera axes); invalid depth gives NaN."""
    h, w = depth_m.shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    z = np.where(depth_m > 0, depth_m, np.nan)
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], -1)


def _read_3dmatch_blocks(path: str | Path, n: int) -> dict[tuple[int, int], np.ndarray]:
    """3DMatch's trajectory layout: blocks of a header line `i j total` and an n×n matrix."""
    lines = [ln.split() for ln in Path(path).read_text().splitlines() if ln.strip()]
    out = {}
    for k in range(0, len(lines) - n, n + 1):
        i, j = int(lines[k][0]), int(lines[k][1])
        out[(i, j)] = np.array(lines[k + 1 : k + 1 + n], dtype=np.float64)
    return out


def read_3dmatch_log(path: str | Path) -> dict[tuple[int, int], np.ndarray]:
    """gt.log: the 4×4 ground-truth pose of each fragment pair."""
    return _read_3dmatch_blocks(path, 4)


def read_3dmatch_info(path: str | Path) -> dict[tuple[int, int], np.ndarray]:
    """gt.info: the 6×6 information matrix of each fragment pair."""
    return _read_3dmatch_blocks(path, 6)


def read_bun_conf(path: str | Path) -> dict[str, np.ndarray]:
    """bun.conf `bmesh FILE tx ty tz qx qy qz qw`: p_world = R(q)ᵀ·p + t (the data README's
    convention), returned as 4×4 scan-to-world matrices."""
    from offline_geometry.common.se3 import quat_xyzw_to_rotmat

    out = {}
    for ln in Path(path).read_text().splitlines():
        w = ln.split()
        if len(w) == 9 and w[0] == "bmesh":
            t = np.array(w[2:5], dtype=np.float64)
            R = quat_xyzw_to_rotmat(np.array(w[5:9], dtype=np.float64))
            T = np.eye(4)
            T[:3, :3] = R.T
            T[:3, 3] = t
            out[w[1]] = T
    return out


def read_obj(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V×3) and triangles (F×3, 0-based) of a Wavefront OBJ (`v x y z [r g b]`,
    `f a b c` with optional `/vt/vn`; polygons are fanned into triangles)."""
    p = Path(path)
    if not p.exists():
        raise GeometryInputError(f"{p}: no such mesh file")
    verts, faces = [], []
    for ln, line in enumerate(p.read_text(errors="replace").splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        try:
            if parts[0] == "v":
                verts.append([float(x) for x in parts[1:4]])
            elif parts[0] == "f":
                idx = [int(tok.split("/")[0]) for tok in parts[1:]]
                idx = [i - 1 if i > 0 else len(verts) + i for i in idx]
                faces.extend([idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1))
        except (ValueError, IndexError):
            raise GeometryInputError(f"{p}:{ln}: malformed OBJ line: {line[:60]!r}") from None
    v = np.array(verts, dtype=np.float64).reshape(-1, 3)
    f = np.array(faces, dtype=np.int64).reshape(-1, 3)
    if len(v) == 0 or len(f) == 0:
        raise GeometryInputError(f"{p}: no vertices or faces")
    if f.min() < 0 or f.max() >= len(v):
        raise GeometryInputError(f"{p}: a face refers to a vertex that does not exist")
    return v, f
