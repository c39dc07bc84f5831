"""The reconstruction benchmark's printed summary (bench.py measures; this says it): each
mesh's scores beside its peer's, per part of the benchmark."""

from __future__ import annotations

PARTS = ("bunny_views", "bunny_few_views", "bunny_points", "7scenes", "7scenes_focal")


def _mesh_line(head: str, ours: dict, peer_name: str, peer: dict | None) -> str:
    """One printed line: our mesh scores and, when the peer ran, its scores and the ratio."""
    line = f"{head} chamfer {ours['chamfer']:.5f} f1 {ours['f1']:.3f} ({ours['time_s']:.1f} s)"
    if peer is not None:
        line += f" | {peer_name} chamfer {peer['chamfer']:.5f} f1 {peer['f1']:.3f}"
        line += f" ({peer['time_s']:.1f} s; chamfer ratio ours/peer "
        line += f"{ours['chamfer'] / peer['chamfer']:.2f})"
    return line


def print_summary(res: dict) -> None:
    """The benchmark's figures, one line per comparison, each with its ratio to the peer."""
    for part in PARTS:
        if not isinstance(res.get(part), dict):
            print(f"{part}: {res.get(part)}")
    for part in ("bunny_views", "bunny_few_views"):
        if isinstance(res.get(part), dict):
            _print_bunny_views(res[part])
    if isinstance(res.get("bunny_points"), dict):
        bp = res["bunny_points"]
        print(_mesh_line(f"bunny range scans ({bp['points']} points): ours SDF", bp,
                         "Open3D Poisson", bp.get("open3d_poisson")))  # fmt: skip
    if isinstance(res.get("7scenes"), dict):
        _print_seven_scenes(res["7scenes"])
    if isinstance(res.get("7scenes_focal"), dict):
        f = res["7scenes_focal"]
        ref = f["kinect_depth"]["withheld_depth_err_median_m"]
        for key in ("former", "classical", "kinect_depth"):
            m = f[key]
            dff = m["depth_err_median_m"]
            per = f"{dff * 100:.2f} cm" if dff is not None else "n/a (it is the reference)"
            print(
                f"7-Scenes focal-stack pipeline ({f['frames']} frames, {f['resolution']}), depth"
                f" from {key}: per-frame depth error {per},"
                f" withheld-depth error {m['withheld_depth_err_median_m'] * 100:.2f} cm"
                f" (ratio to fusing the Kinect depth {m['withheld_depth_err_median_m'] / ref:.2f})"
            )


def _print_bunny_views(b: dict) -> None:
    print(_mesh_line(f"bunny ({b['views']} views, {b['resolution']}): ours TSDF", b["tsdf"],
                     "Open3D", b.get("open3d_tsdf")))  # fmt: skip
    if "chamfer_floor" in b:
        print(f"bunny views: a perfect mesh scores chamfer {b['chamfer_floor']:.5f} (the"
              " sampling floor of the metric)")  # fmt: skip
    for key in ("wavelet_sdf", "sdf"):
        m = b[key]
        print(
            f"bunny views, {key} ({m['sdf_loss']} loss, {m['iters']} steps): chamfer"
            f" {m['chamfer']:.5f} f1 {m['f1']:.3f} ({m['time_s']:.0f} s) | ratio to our TSDF"
            f" {m['chamfer'] / b['tsdf']['chamfer']:.2f} (goal for wavelet_sdf <= 0.8, and"
            " below sdf)"
        )


def _print_seven_scenes(s: dict) -> None:
    t = s["tsdf"]
    line = (
        f"7-Scenes withheld depth error (median): ours TSDF {t['depth_err_median_m'] * 100:.2f} cm"
    )
    line += f" ({t['fuse_ms_per_frame']:.0f} ms/frame)"
    if "open3d_tsdf" in s:
        o = s["open3d_tsdf"]
        line += f" | Open3D {o['depth_err_median_m'] * 100:.2f} cm"
        line += f" (ratio {t['depth_err_median_m'] / o['depth_err_median_m']:.2f})"
    print(line)
    for key in ("wavelet_sdf", "sdf"):
        m = s[key]
        if isinstance(m, dict):
            print(
                f"7-Scenes withheld depth error (median), {key} ({m['resolution']},"
                f" {m['sdf_loss']} loss, {m['iters']} steps):"
                f" {m['depth_err_median_m'] * 100:.2f} cm"
                f" ({m['time_s']:.0f} s) | ratio to our TSDF"
                f" {m['depth_err_median_m'] / t['depth_err_median_m']:.1f}"
            )
    pl = s["pipeline"]
    line = (
        f"7-Scenes pipeline, estimated poses: ATE {s['pipeline_ate_m'] * 100:.2f} cm RMSE,"
        f" withheld depth error {pl['withheld_depth_err_median_m'] * 100:.2f} cm,"
        f" {pl['stages']['poses']['s']:.0f} s for poses"
    )
    if "open3d_icp" in s:
        o = s["open3d_icp"]
        line += f" | Open3D chained ICP ATE {o['ate_rmse_m'] * 100:.2f} cm"
        line += f" (ratio ours/Open3D {s['pipeline_ate_m'] / o['ate_rmse_m']:.2f})"
    print(line)
