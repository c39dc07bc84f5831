"""The benchmark's peers, from Open3D (not a runtime need; `pip install .[geometry-bench]`):
its TSDF, its screened Poisson and its chained point-to-plane ICP on the same inputs.
Each returns None when Open3D is not installed or gives nothing, and the bench says so."""

from __future__ import annotations

import numpy as np

from offline_geometry.reconstruction.tsdf import Mesh


def open3d_tsdf(depths, poses, K, voxel: float, trunc: float, hw) -> Mesh | None:
    try:
        import open3d as o3d
        import open3d.core as o3c
    except ImportError:
        return None
    h, w = hw
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"),
        attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)),
        voxel_size=voxel,
        block_resolution=16,
        block_count=100_000,
    )
    # Open3D's integration reads the pixel floor(u) (a cast), ours and OpenCV's convention the
    # nearest, rint(u): half a pixel apart. The peer gets cx, cy + ½ so that both read the
    # same pixel (without it the exact rendered bunny costs it ~0.2 mm of Chamfer).
    Kp = np.array(K, dtype=np.float64)
    Kp[0, 2] += 0.5
    Kp[1, 2] += 0.5
    intr = o3c.Tensor(Kp, o3c.Dtype.Float64)
    mult = trunc / voxel  # Open3D takes the truncation in voxels
    grey = o3d.t.geometry.Image(o3c.Tensor(np.full((h, w, 3), 0.5, np.float32)))
    for d, T in zip(depths, poses):
        ext = o3c.Tensor(np.linalg.inv(T), o3c.Dtype.Float64)
        dimg = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(d, dtype=np.float32)))
        dmax = float(d.max()) + trunc
        coords = vbg.compute_unique_block_coordinates(dimg, intr, ext, 1.0, dmax, mult)
        vbg.integrate(coords, dimg, grey, intr, intr, ext, 1.0, dmax, mult)
    m = vbg.extract_triangle_mesh().to_legacy()
    if len(m.triangles) == 0:
        return None
    return Mesh(np.asarray(m.vertices), np.asarray(m.triangles))


def open3d_poisson(cloud, depth: int = 8) -> Mesh | None:
    """The peer of the point path: Open3D's screened Poisson reconstruction of the same
    oriented points, trimmed at the 5 % lowest-density vertices (its tutorial's recipe)."""
    try:
        import open3d as o3d
    except ImportError:
        return None
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.points))
    pc.normals = o3d.utility.Vector3dVector(cloud.normals)
    m, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pc, depth=depth)
    dens = np.asarray(dens)
    m.remove_vertices_by_mask(dens < np.quantile(dens, 0.05))
    if len(m.triangles) == 0:
        return None
    return Mesh(np.asarray(m.vertices), np.asarray(m.triangles))


def open3d_trajectory(frames, cfg) -> list[np.ndarray] | None:
    """Open3D's pairwise point-to-plane ICP chained frame to frame (its multiway-registration
    tutorial's odometry), coarse to fine on the same voxel schedule and the same points."""
    try:
        import open3d as o3d
    except ImportError:
        return None
    from offline_geometry.pipeline import frame_points

    reg = o3d.pipelines.registration

    def cloud(f, v):
        pc = o3d.geometry.PointCloud(
            o3d.utility.Vector3dVector(frame_points(f, v, cfg.max_depth_m))
        )
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * v, max_nn=30))
        pc.orient_normals_towards_camera_location(np.zeros(3))
        return pc

    poses, vel = [np.eye(4)], np.eye(4)
    prev = {v: cloud(frames[0], v) for v in cfg.icp_voxels_m}
    for f in frames[1:]:
        cur = {v: cloud(f, v) for v in cfg.icp_voxels_m}
        rel = vel
        for v, md in zip(cfg.icp_voxels_m, cfg.icp_max_dist_m):
            r = reg.registration_icp(
                cur[v], prev[v], md, rel, reg.TransformationEstimationPointToPlane(),
                reg.ICPConvergenceCriteria(max_iteration=cfg.icp_iters),
            )  # fmt: skip
            rel = np.asarray(r.transformation)
        poses.append(poses[-1] @ rel)
        vel, prev = rel, cur
    return poses
