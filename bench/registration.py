"""Point-cloud registration: the shipped surfel model, alone and with its ICP
check, against its peer, Open3D's FPFH + RANSAC + ICP, and ICP from identity, on the
held-out 7-Scenes pairs, the robustness and sparse-input tables, 3DMatch redkitchen 0↔4
and the bunny scans. Prints a summary with the ratios to Open3D; the full JSON goes to
runs/bench_registration.json. Options pass through (`--pairs 20` for a quick run)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from offline_geometry.registration.bench import main  # noqa: E402


def summary(res: dict) -> list[str]:
    lines = []
    s = res["7scenes_held_out"]
    lines.append("7-Scenes held-out pairs (frames 140-199, source turned up to 180°):")
    for m in ("ours", "ours+icp", "open3d", "icp"):
        r = s.get(m, {})
        if "RR" not in r:
            lines.append(f"  {m:9s} {r.get('unavailable', 'not run')}")
            continue
        re, te = r["RE_deg_mean_success"], r["TE_m_mean_success"]
        ratio = f"  RR/open3d {r['RR_vs_open3d']:.2f}" if r.get("RR_vs_open3d") else ""
        tr = f" time/open3d {r['time_vs_open3d']:.2f}" if r.get("time_vs_open3d") else ""
        lines.append(
            f"  {m:9s} RR {r['RR']:.2f}  RE {re or float('nan'):.2f}°  TE "
            f"{100 * (te or float('nan')):.1f} cm  F1 {r['F1_mean']:.3f}  "
            f"{r['time_s_per_pair_median']:.3f} s/pair"
            f"{ratio}{tr}"
        )
    if "free_space_check" in s.get("ours+icp", {}):
        f = s["ours+icp"]["free_space_check"]
        lines.append(
            f"  free-space check: {f['past_top_k']} pairs checked past the top 8, "
            f"{f['no_consistent_pose']} with no consistent pose"
        )
    if "surfels_s_per_frame_median" in s:
        lines.append(f"  surfels (SLIC) {s['surfels_s_per_frame_median']:.2f} s/frame")
    if "encoder_flops_floor" in s:
        f = s["encoder_flops_floor"]
        vs = f" = {f['pair_vs_open3d']:.2f}x open3d" if f.get("pair_vs_open3d") else ""
        lines.append(
            f"  arithmetic floor of the two encodes: {f['gflop_per_pair']:.2f} GFLOP at "
            f"{f['dense_gflops_measured']:.0f} GFLOP/s = {f['pair_s']:.3f} s/pair{vs}"
        )
    for level, row in res.get("robustness", {}).items():
        rr = "  ".join(f"{m} {v['RR']:.2f}" for m, v in row.items() if "RR" in v)
        lines.append(f"robustness {level}: RR {rr}")
    for n, row in res.get("sparse", {}).items():
        rr = "  ".join(f"{m} {v['RR']:.2f}" for m, v in row.items() if "RR" in v)
        lines.append(f"sparse {n} surfels: RR {rr}")
    for m, r in res.get("3dmatch_redkitchen_0_4", {}).items():
        if isinstance(r, dict) and "RE_deg" in r:
            lines.append(
                f"3DMatch 0-4 {m}: success {r['success_3dmatch_style']}/{r['success_official']}"
                f" RE {r['RE_deg']:.2f}° TE {100 * r['TE_m']:.1f} cm F1 {r['F1']:.3f}"
            )
    for pair, row in res.get("bunny", {}).items():
        if isinstance(row, dict):
            ok = "  ".join(f"{m} {'ok' if v['success'] else 'FAIL'}" for m, v in row.items())
            lines.append(f"bunny {pair}: {ok}")
    return lines


if __name__ == "__main__":
    out = REPO / "runs" / "bench_registration.json"
    out.parent.mkdir(exist_ok=True)
    rc = main(["--json", str(out), *sys.argv[1:]])
    print("\n".join(summary(json.loads(out.read_text()))))
    sys.exit(rc)
