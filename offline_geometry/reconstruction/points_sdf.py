"""The point-cloud path of the reconstruction: oriented points in, a signed distance learnt
by direct implicit fitting, a mesh out.

The thesis's shape experiments supervise an occupancy/SDF network with ground-truth signed
distances (occupancy BCE + L1 SDF). A raw scan has no ground-truth SDF, so this path fits
the network to the points themselves, as IGR does (Gropp et al. 2020, "Implicit Geometric
Regularization"), the option the issue names:

    L = mean_surface(|f(x)| + τ·(1 − cos(∇f(x), n)))  +  λ·mean_space((‖∇f(x)‖ − 1)²)
        + μ·mean_space(exp(−α·|f(x)|))

the first term puts the zero level set through the points with the given normals, the
Eikonal term makes f a distance, and the last (SIREN's off-surface term) keeps the zero
set from creeping into empty space. "Space" samples are Gaussian perturbations of the
surface points (σ = the distance to each point's k-th neighbour, IGR's local scale) plus
uniform samples in the box. The network is an MLP with softplus(β = 100) and the
geometric initialisation of SAL (Atzmon & Lipman 2020), which starts f as the distance to a
sphere, so the sign is right from the first step.

The points are centred and scaled into the unit ball before fitting; the mesh is brought
back into the input's units.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from offline_geometry.common.io import Cloud, GeometryInputError, check_cloud
from offline_geometry.reconstruction.tsdf import Mesh, ReconstructionError, marching_cubes


@dataclass
class PointsSDFConfig:
    hidden: int = 128
    layers: int = 4  # hidden layers
    iters: int = 1500
    batch: int = 4096  # surface points per step (as many space samples)
    lr: float = 1e-3
    tau_normal: float = 1.0
    lam_eikonal: float = 0.1
    mu_off: float = 0.02
    alpha_off: float = 100.0
    knn_sigma: int = 50  # IGR's local scale: distance to this neighbour
    resolution: int = 128  # marching-cubes grid along the longest side
    max_points: int = 100_000  # random subset fitted (the mesh is scored on all)
    seed: int = 0
    threads: int = 0  # torch threads (0: torch's default)


def _mlp(cfg: PointsSDFConfig):
    from torch import nn

    class SDFNet(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            dims = [3] + [cfg.hidden] * cfg.layers + [1]
            self.lins = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))
            self.act = nn.Softplus(beta=100)
            r = 0.5  # SAL geometric init: f(x) ≈ ‖x‖ − r
            for i, lin in enumerate(self.lins):
                if i == len(self.lins) - 1:
                    nn.init.normal_(lin.weight, math.sqrt(math.pi) / math.sqrt(dims[i]), 1e-4)
                    nn.init.constant_(lin.bias, -r)
                else:
                    nn.init.normal_(lin.weight, 0.0, math.sqrt(2) / math.sqrt(dims[i + 1]))
                    nn.init.zeros_(lin.bias)

        def forward(self, x):
            for lin in self.lins[:-1]:
                x = self.act(lin(x))
            return self.lins[-1](x)[..., 0]

    return SDFNet()


@dataclass
class FittedSDF:
    net: object  # the torch module
    centre: np.ndarray
    scale: float  # unit-ball coordinates = (x − centre) / scale
    lo: np.ndarray  # box of the input, input units
    hi: np.ndarray
    history: list[dict]
    time_s: float
    device: str = "cpu"  # where the network lives (--device)

    def __call__(self, x: np.ndarray, chunk: int = 65536) -> np.ndarray:
        """Signed distance at x (N×3, input units), in input units."""
        import torch

        out = []
        with torch.no_grad():
            for i in range(0, len(x), chunk):
                q = torch.from_numpy(
                    ((x[i : i + chunk] - self.centre) / self.scale).astype(np.float32)
                ).to(self.device)
                out.append(self.net(q).cpu().numpy())
        return np.concatenate(out).astype(np.float64) * self.scale


def igr_terms(fn, surface, normals, space):
    """IGR's terms for an SDF `fn` (points → values): mean |f| on the surface points,
    mean (1 − cos(∇f, n)) against their normals, and the Eikonal mean (‖∇f‖ − 1)² on the
    space samples; also f at the space samples."""
    import torch

    b = len(surface)
    xs = torch.cat([surface, space]).requires_grad_(True)
    with torch.enable_grad():
        f = fn(xs).reshape(-1)
        (g,) = torch.autograd.grad(f.sum(), xs, create_graph=True)
    l_surf = f[:b].abs().mean()
    l_norm = (1 - torch.nn.functional.cosine_similarity(g[:b], normals, dim=1)).mean()
    l_eik = ((g[b:].norm(dim=1) - 1) ** 2).mean()
    return l_surf, l_norm, l_eik, f[b:]


def fit_points_sdf(
    cloud: Cloud, cfg: PointsSDFConfig | None = None, progress: bool = False, device="cpu"
) -> FittedSDF:
    """Fit an SDF to an oriented point cloud (normals required: see `oriented_cloud`).
    `device` (cpu, cuda, auto: common/device.py): where the network and the points live;
    the random draws stay on the CPU's generator, so a seed gives the same samples on
    every device."""
    import torch
    from scipy.spatial import cKDTree

    from offline_geometry.common.device import pick_device
    from offline_geometry.common.timing import perf_ns

    dev = pick_device(device)

    cfg = cfg or PointsSDFConfig()
    check_cloud(cloud, min_points=16)
    if cloud.normals is None:
        raise GeometryInputError(f"{cloud.source or 'cloud'}: the point path needs normals")
    n_ok = np.linalg.norm(cloud.normals, axis=1)
    if not np.all(np.isfinite(n_ok)) or np.any(n_ok < 0.5):
        raise GeometryInputError(f"{cloud.source or 'cloud'}: normals must be finite unit vectors")
    t0 = perf_ns()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    rng = np.random.default_rng(cfg.seed)
    torch.manual_seed(cfg.seed)
    pts, nrm = cloud.points, cloud.normals / n_ok[:, None]
    if len(pts) > cfg.max_points:
        keep = rng.choice(len(pts), cfg.max_points, replace=False)
        pts, nrm = pts[keep], nrm[keep]
    lo, hi = cloud.points.min(0), cloud.points.max(0)
    centre = 0.5 * (lo + hi)
    scale = float(np.linalg.norm(hi - lo)) / 2 / 0.8  # the cloud fills 80 % of the unit ball
    p = (pts - centre) / scale
    k = min(cfg.knn_sigma, len(p) - 1)
    sig = cKDTree(p).query(p, k=k + 1)[0][:, -1]
    P = torch.from_numpy(p.astype(np.float32)).to(dev)
    N = torch.from_numpy(nrm.astype(np.float32)).to(dev)
    S = torch.from_numpy(sig.astype(np.float32)).to(dev)
    net = _mlp(cfg).to(dev)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.iters, eta_min=cfg.lr * 0.05)
    gen = torch.Generator().manual_seed(cfg.seed)
    history = []
    it = range(cfg.iters)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="points-sdf", unit="it")
    b = min(cfg.batch, len(p))
    for step in it:
        idx = torch.randint(0, len(P), (b,), generator=gen).to(dev)
        x = P[idx]
        local = x + torch.randn(x.shape, generator=gen).to(dev) * S[idx, None]
        glob = torch.rand((b // 8, 3), generator=gen).to(dev) * 2 - 1
        l_surf, l_norm, l_eik, f_space = igr_terms(net, x, N[idx], torch.cat([local, glob]))
        l_off = torch.exp(-cfg.alpha_off * f_space.abs()).mean()
        loss = l_surf + cfg.tau_normal * l_norm + cfg.lam_eikonal * l_eik + cfg.mu_off * l_off
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if step % 100 == 0 or step == cfg.iters - 1:
            history.append(
                {
                    "iter": step,
                    "loss": loss.detach().item(),
                    "surface": l_surf.detach().item(),
                    "normal": l_norm.detach().item(),
                    "eikonal": l_eik.detach().item(),
                }
            )
            if progress:
                it.set_postfix(loss=f"{loss.detach().item():.4f}")
    if not all(math.isfinite(h["loss"]) for h in history):
        raise ReconstructionError("the SDF fit diverged (a non-finite loss)")
    net.eval()
    return FittedSDF(net, centre, scale, lo, hi, history, (perf_ns() - t0) * 1e-9, str(dev))


def extract_mesh(sdf: FittedSDF, resolution: int = 128, pad: float = 0.05) -> Mesh:
    """Marching cubes of the fitted SDF on a grid over the input's box (padded by `pad` of
    its size), `resolution` cells along the longest side; only the largest connected
    piece and pieces at least 1 % of its area are kept (IGR-style fits can leave small
    spurious islands far from the data)."""
    ext = sdf.hi - sdf.lo
    lo = sdf.lo - pad * ext.max()
    voxel = float((ext.max() * (1 + 2 * pad)) / resolution)
    dims = np.ceil((sdf.hi + pad * ext.max() - lo) / voxel).astype(int)
    return mesh_of_sdf(sdf, lo, voxel, tuple(dims))


def mesh_of_sdf(fn, lo: np.ndarray, voxel: float, dims, chunk: int = 131072) -> Mesh:
    """Sample a signed distance `fn` (N×3 → N) at the centres of a dims grid of `voxel` cells
    from `lo`, in chunks; marching cubes; the small islands dropped (`largest_pieces`)."""
    axes = [lo[i] + (np.arange(dims[i]) + 0.5) * voxel for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    field = np.concatenate([fn(grid[i : i + chunk]) for i in range(0, len(grid), chunk)])
    return largest_pieces(marching_cubes(field.reshape(tuple(dims)), None, lo, voxel))


def largest_pieces(mesh: Mesh, min_frac: float = 0.01) -> Mesh:
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    f = mesh.faces
    nv = len(mesh.vertices)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    adj = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(nv, nv))
    ncomp, lab = connected_components(adj, directed=False)
    if ncomp == 1:
        return mesh
    v = mesh.vertices
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    comp_area = np.bincount(lab[f[:, 0]], weights=area, minlength=ncomp)
    keep_c = comp_area >= min_frac * comp_area.max()
    keep_f = keep_c[lab[f[:, 0]]]
    used = np.unique(f[keep_f])
    remap = -np.ones(nv, np.int64)
    remap[used] = np.arange(len(used))
    normals = None if mesh.normals is None else mesh.normals[used]
    return Mesh(v[used], remap[f[keep_f]], normals)


def oriented_cloud(path: str | Path, k: int = 16) -> Cloud:
    """Oriented points from a file.

    - A point-cloud file (PLY, PCD, NPY): its normals if it has them, else PCA normals of k
      neighbours oriented towards the origin (a scanner's position in its own frame).
    - A Stanford `.conf` file (bun.conf): every listed scan that exists beside it, each
      given PCA normals in its own frame oriented towards the scanner (the Cyberware
      scanner looks down −z of the scan frame, so the view point is far along +z; checked
      against the reconstructed mesh, 99.9 % of normals agree with its outward normals),
      then moved into the world frame (the data README's convention). Scans it lists that
      are missing are skipped; none at all is an error.
    """
    from offline_geometry.common.io import read_bun_conf, read_cloud
    from offline_geometry.registration.icp import estimate_normals

    p = Path(path)
    if p.suffix.lower() == ".conf":
        pts, nrm, used = [], [], []
        for name, T in read_bun_conf(p).items():
            f = p.parent / name
            if not f.exists():
                continue
            c = check_cloud(read_cloud(f))
            n = estimate_normals(c.points, k, viewpoint=np.array([0.0, 0.0, 1e3]))
            pts.append(c.points @ T[:3, :3].T + T[:3, 3])
            nrm.append(n @ T[:3, :3].T)
            used.append(name)
        if not pts:
            raise GeometryInputError(f"{p}: none of the scans it lists is beside it")
        return Cloud(np.concatenate(pts), np.concatenate(nrm), source=f"{p} ({', '.join(used)})")
    c = check_cloud(read_cloud(p))
    if c.normals is None:
        c = Cloud(c.points, estimate_normals(c.points, k), c.colors, c.source)
    return c


def reconstruct_points(
    path: str | Path,
    out: str | Path,
    cfg: PointsSDFConfig | None = None,
    progress: bool = True,
    device="cpu",
) -> dict:
    """File → oriented points → fitted SDF → mesh written to `out`; returns a report."""
    from offline_geometry.common.timing import perf_ns
    from offline_geometry.reconstruction.tsdf import write_mesh

    cfg = cfg or PointsSDFConfig()
    cloud = oriented_cloud(path)
    sdf = fit_points_sdf(cloud, cfg, progress=progress, device=device)
    t0 = perf_ns()
    mesh = extract_mesh(sdf, cfg.resolution)
    t_mc = (perf_ns() - t0) * 1e-9
    return {
        "mesh": write_mesh(mesh, out),
        "points": len(cloud),
        "source": cloud.source,
        "vertices": len(mesh.vertices),
        "faces": len(mesh.faces),
        "fit_s": sdf.time_s,
        "marching_cubes_s": t_mc,
        "final_loss": sdf.history[-1],
        "device": sdf.device,
        "config": asdict(cfg),
    }
