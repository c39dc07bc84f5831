"""What the registration benchmarks share: the data's place, the peer (Open3D's
pipeline), the correspondence F1 and the success rule."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from offline_geometry.common import se3

SHARED = Path(__file__).resolve().parents[3] / "shared" / "data"
F1_TAU_M = 0.10  # inlier distance of the correspondence F1 (3DMatch's 10 cm)


def open3d_pipeline(src: np.ndarray, tgt: np.ndarray, voxel: float, seed: int = 0):
    """Open3D's global-registration tutorial: FPFH + RANSAC + point-to-plane ICP."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    o3d.utility.random.seed(seed)

    def prep(p):
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
        f = reg.compute_fpfh_feature(
            pc, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100)
        )
        return pc, f

    (ps, fs), (pt, ft) = prep(src), prep(tgt)
    dist = 1.5 * voxel
    ransac = reg.registration_ransac_based_on_feature_matching(
        ps,
        pt,
        fs,
        ft,
        True,
        dist,
        reg.TransformationEstimationPointToPoint(False),
        3,
        [
            reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
            reg.CorrespondenceCheckerBasedOnDistance(dist),
        ],
        reg.RANSACConvergenceCriteria(100000, 0.999),
    )
    icp = reg.registration_icp(
        ps, pt, 0.4 * voxel, ransac.transformation, reg.TransformationEstimationPointToPlane()
    )
    return np.asarray(icp.transformation)


def inlier_f1(src: np.ndarray, tgt: np.ndarray, T: np.ndarray, T_gt: np.ndarray, tau: float):
    """F1 of inlier correspondences, with the standard precision and recall (not the
    thesis code's √recall). The estimate's correspondences are each source point's
    nearest target point under T, kept when within tau; one is right when the ground
    truth puts the pair within tau too. The ground-truth set is the same construction
    under T_gt. Precision: right / kept; recall: right / ground-truth set."""
    from scipy.spatial import cKDTree

    tree = cKDTree(tgt)
    d, j = tree.query(se3.transform(T, src), distance_upper_bound=tau)
    kept = np.isfinite(d)
    err = np.linalg.norm(se3.transform(T_gt, src[kept]) - tgt[j[kept]], axis=1)
    n_right = int(np.count_nonzero(err < tau))
    d_gt = tree.query(se3.transform(T_gt, src), distance_upper_bound=tau)[0]
    n_gt = int(np.isfinite(d_gt).sum())
    p = n_right / max(int(kept.sum()), 1)
    r = n_right / max(n_gt, 1)
    return 0.0 if p + r == 0 else 2 * p * r / (p + r)


def _score(T_gt: np.ndarray, T: np.ndarray) -> tuple[bool, float, float]:
    re = se3.rotation_error_deg(T_gt[:3, :3], T[:3, :3])
    te = se3.translation_error(T_gt[:3, 3], T[:3, 3])
    return (re < 15.0 and te < 0.30), re, te
