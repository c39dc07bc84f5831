"""`register` on real scans as a user runs it (issue 37): each case through
`registration.clouds.register_clouds`, the code behind `python -m offline_geometry register`,
with its defaults (no rescaling by hand), and Open3D's FPFH + RANSAC + ICP on the same
scans at the same voxel in the same run.

Cases (ground truth from bun.conf and gt.log, ../shared/data/registration):
- the Stanford bunny scans bun045, bun090, bun180, bun270, bun315 → bun000 (metres, the
  object ~0.15 m across); success within 5° and 5 mm;
- two copies of bun000 under large random rotations (seed 37, angles ≥ 90°) → bun000;
- 3DMatch redkitchen fragment 4 → 0; success within 15° and 30 cm;
- the same bunny pair in millimetres (bun045 → bun000, ×1000): the pose must be the
  metre result in other units (not counted as a case);
- two unrelated clouds of one size (bun000 against the redkitchen fragment scaled to the
  bunny's extent): every method must say `converged: false`.

`check-only` is surfel+icp's search and verdict with no model (the 60 group rotations in
a fixed order): what surfel+icp does better than it is what the model adds.

Prints one row per case and method (RE, TE, success, converged, fitness, RMSE in voxels,
time) and the score, ours against Open3D's. `--json FILE` writes the rows.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from offline_geometry.common import se3  # noqa: E402
from offline_geometry.common.io import (  # noqa: E402
    read_3dmatch_log,
    read_bun_conf,
    read_cloud,
)
from offline_geometry.registration.clouds import extent, register_clouds  # noqa: E402
from offline_geometry.registration.register import LearnedRegistration  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "registration"


def random_rotation(rng: np.random.Generator, min_deg: float) -> np.ndarray:
    while True:
        R = se3.random_rotation(rng)
        if se3.rotation_error_deg(np.eye(3), R) >= min_deg:
            return R


def cases() -> list[dict]:
    out = []
    b = DATA / "bunny"
    conf = read_bun_conf(b / "bun.conf")
    tgt = read_cloud(b / "bun000.ply").points
    for name in ("bun045", "bun090", "bun180", "bun270", "bun315"):
        src = read_cloud(b / f"{name}.ply").points
        T = np.linalg.inv(conf["bun000.ply"]) @ conf[f"{name}.ply"]
        out.append(dict(name=f"{name}->bun000", src=src, tgt=tgt, T=T, re=5.0, te=0.005))
    rng = np.random.default_rng(37)
    for i in range(2):
        R = random_rotation(rng, 90.0)
        t = rng.uniform(-0.1, 0.1, 3)
        T = se3.make_T(R, t)
        out.append(
            dict(
                name=f"bun000 rotated {i + 1}",
                src=se3.transform(np.linalg.inv(T), tgt),
                tgt=tgt,
                T=T,
                re=5.0,
                te=0.005,
            )
        )
    k = DATA / "3dmatch_redkitchen"
    src4, src0 = read_cloud(k / "cloud_bin_4.ply").points, read_cloud(k / "cloud_bin_0.ply").points
    T = read_3dmatch_log(k / "gt.log")[(0, 4)]
    out.append(dict(name="3dmatch redkitchen 4->0", src=src4, tgt=src0, T=T, re=15.0, te=0.30))
    c045 = out[0]
    out.append(
        dict(
            name="bun045->bun000 in mm",
            src=c045["src"] * 1000,
            tgt=tgt * 1000,
            T=se3.make_T(c045["T"][:3, :3], c045["T"][:3, 3] * 1000),
            re=5.0,
            te=5.0,
            counted=False,
        )
    )
    frag = src0 * (extent(tgt) / extent(src0))
    out.append(
        dict(
            name="unrelated (bunny vs a room)",
            src=frag,
            tgt=tgt,
            T=None,
            re=5.0,
            te=0.005,
            counted=False,
        )
    )
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json")
    ap.add_argument("--methods", default="icp,surfel,surfel+icp,check-only,open3d")
    a = ap.parse_args(argv)
    methods = a.methods.split(",")
    try:
        import open3d  # noqa: F401

        from offline_geometry.registration.bench import open3d_pipeline
    except ImportError:
        open3d_pipeline = None
        methods = [m for m in methods if m != "open3d"]
        print("open3d missing (make bench installs it): no peer rows")
    model = LearnedRegistration()
    rows = []
    print(f"{'case':30s} {'method':11s} {'RE deg':>8s} {'TE':>9s} ok  conv  fit  rmse/vox  time s")
    for c in cases():
        for m in methods:
            t0 = time.perf_counter()
            if m == "open3d":
                from offline_geometry.common.points import voxel_down

                vox = max(extent(c["src"]), extent(c["tgt"])) / 50
                T = open3d_pipeline(voxel_down(c["src"], vox), voxel_down(c["tgt"], vox), vox)
                conv, fit, rv = None, float("nan"), float("nan")
            else:
                r = register_clouds(c["src"], c["tgt"], m, model=model)
                T, conv, fit, rv = r.T, r.converged, r.fitness, r.inlier_rmse / r.voxel
            dt = time.perf_counter() - t0
            if c["T"] is None:
                re = te = float("nan")
                ok = conv is False  # the right answer is "failed"
            else:
                re = se3.rotation_error_deg(c["T"][:3, :3], T[:3, :3])
                te = se3.translation_error(c["T"][:3, 3], T[:3, 3])
                ok = bool(re < c["re"] and te < c["te"])
            rows.append(
                dict(
                    case=c["name"],
                    method=m,
                    RE_deg=re,
                    TE=te,
                    success=ok,
                    converged=conv,
                    fitness=fit,
                    rmse_voxels=rv,
                    time_s=dt,
                    counted=c.get("counted", True),
                )
            )
            print(
                f"{c['name']:30s} {m:11s} {re:8.2f} {te:9.4f} {'y' if ok else 'n':2s}  "
                f"{str(conv)[0]:4s} {fit:5.2f} {rv:6.2f}  {dt:6.2f}",
                flush=True,
            )
    print()
    median_s = {}
    for m in methods:
        mine = [r for r in rows if r["method"] == m and r["counted"]]
        wrong_but_converged = sum(1 for r in mine if not r["success"] and r["converged"])
        median_s[m] = t = float(np.median([r["time_s"] for r in mine]))
        print(
            f"{m:11s} {sum(r['success'] for r in mine)}/{len(mine)} cases; "
            f"wrong poses reported converged: {wrong_but_converged}; median time {t:.2f} s"
        )
    for peer in ("check-only", "open3d"):
        if peer in median_s and "surfel+icp" in median_s:
            ratio = median_s["surfel+icp"] / median_s[peer]
            print(f"surfel+icp / {peer} median time: {ratio:.2f}x")
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
