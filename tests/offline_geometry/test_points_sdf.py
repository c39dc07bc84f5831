"""Issue 10, the point path: an SDF fitted to oriented points (IGR-style), marching cubes,
the bunny scans' orientation, the CLI and its errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from offline_geometry.common.io import Cloud, GeometryInputError
from offline_geometry.common.metrics import sample_surface, surface_metrics
from offline_geometry.reconstruction.points_sdf import (
    PointsSDFConfig,
    extract_mesh,
    fit_points_sdf,
    largest_pieces,
    oriented_cloud,
)
from offline_geometry.reconstruction.tsdf import Mesh

BUNNY = Path(__file__).resolve().parents[3] / "shared" / "data" / "registration" / "bunny"
SMALL = PointsSDFConfig(hidden=64, layers=3, iters=300, batch=1024, threads=2)


def _torus(n: int, rng, R=1.0, r=0.4, scale=0.05, offset=(1.0, -2.0, 0.5)):
    u, v = rng.uniform(0, 2 * np.pi, (2, n))
    p = np.stack([(R + r * np.cos(v)) * np.cos(u), (R + r * np.cos(v)) * np.sin(u), r * np.sin(v)])
    c = np.stack([R * np.cos(u), R * np.sin(u), 0 * u])
    return (p.T * scale + offset), ((p - c) / r).T


def test_the_fitted_sdf_recovers_a_torus_in_the_inputs_units():
    """A torus of tube radius 2 cm far from the origin: the fitted field is a signed distance
    (negative inside the tube, about the true distance near the surface), and the mesh lies
    on the surface well within a voxel; the hole stays open (genus is kept)."""
    rng = np.random.default_rng(0)
    p, n = _torus(8000, rng)
    sdf = fit_points_sdf(Cloud(p, n, source="torus"), SMALL)
    off = np.array([1.0, -2.0, 0.5])
    ring = off + 0.05 * np.array([1.0, 0.0, 0.0])  # the tube's centre line: inside
    centre = off  # the hole: outside, 0.05 − 0.02 = 0.03 from the surface
    f = sdf(np.stack([ring, centre]))
    assert f[0] < -0.01 and f[1] == pytest.approx(0.03, abs=0.008)
    mesh = extract_mesh(sdf, resolution=64)
    s, _ = sample_surface(mesh.vertices, mesh.faces, 20000, rng)
    m = surface_metrics(s, p, tau=0.002)
    voxel = 0.14 * 1.1 / 64
    assert m["chamfer"] < 0.5 * voxel, m
    assert m["f1"] > 0.9, m
    assert sdf.history[-1]["loss"] < sdf.history[0]["loss"]


def test_largest_pieces_drops_small_islands():
    v = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [5, 5, 5], [5.1, 5, 5], [5, 5.1, 5]], float)
    f = np.array([[0, 1, 2], [3, 4, 5]])
    out = largest_pieces(Mesh(v, f))
    assert len(out.faces) == 1 and len(out.vertices) == 3
    assert out.faces.max() == 2


def test_bad_points_are_refused_with_the_reason(tmp_path):
    rng = np.random.default_rng(1)
    p, n = _torus(200, rng)
    with pytest.raises(GeometryInputError, match="needs normals"):
        fit_points_sdf(Cloud(p, None), SMALL)
    bad = n.copy()
    bad[3] = np.nan
    with pytest.raises(GeometryInputError, match="finite unit"):
        fit_points_sdf(Cloud(p, bad), SMALL)
    with pytest.raises(GeometryInputError):
        fit_points_sdf(Cloud(p[:5], n[:5]), SMALL)
    conf = tmp_path / "scans.conf"
    conf.write_text("bmesh missing.ply 0 0 0 0 0 0 1\n")
    with pytest.raises(GeometryInputError, match="none of the scans"):
        oriented_cloud(conf)


@pytest.mark.skipif(not BUNNY.exists(), reason="../shared/data/registration/bunny is absent")
def test_bunny_scans_are_oriented_outwards():
    """The six real scans, registered through bun.conf, with normals towards each scan's
    scanner: they agree with the reconstructed mesh's outward normals."""
    from scipy.spatial import cKDTree

    from offline_geometry.common.io import read_obj

    c = oriented_cloud(BUNNY / "bun.conf")
    assert len(c) > 200_000 and c.source.count(".ply") == 6
    v, f = read_obj(BUNNY.parents[1] / "meshes" / "stanford_bunny.obj")
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True) + 1e-12
    d, j = cKDTree(v[f].mean(1)).query(c.points)
    assert np.median(d) < 0.003  # registered onto the mesh (metres)
    assert np.mean(np.sum(c.normals * fn[j], 1) > 0) > 0.98


def test_cli_reconstruct_points_and_its_errors(tmp_path, capsys):
    from offline_geometry.cli import main

    rng = np.random.default_rng(2)
    p, n = _torus(3000, rng)
    np.save(tmp_path / "torus.npy", np.hstack([p, n]))
    out = tmp_path / "torus.ply"
    rc = main(["reconstruct-points", str(tmp_path / "torus.npy"), "--out", str(out),
               "--iters", "60", "--resolution", "32", "--json"])  # fmt: skip
    assert rc == 0 and out.exists()
    rep = json.loads(capsys.readouterr().out)
    assert rep["points"] == 3000 and rep["faces"] > 100 and rep["mesh"] == str(out)
    np.save(tmp_path / "flat.npy", np.zeros((50, 3)))
    assert main(["reconstruct-points", str(tmp_path / "flat.npy"), "--out", str(out)]) == 2
    assert "error:" in capsys.readouterr().err
    stl = str(tmp_path / "torus.stl")
    assert main(["reconstruct-points", str(tmp_path / "torus.npy"), "--out", stl]) == 2
    assert "write a .ply or .obj mesh" in capsys.readouterr().err
