"""Reconstruction quality of the mapper's ablations and of classical baselines on one simulated street.

    python bench/bench_quality.py --out out/bench [--frames 100] [--seed 0] [--noise 0.02]
                                  [--beams 64] [--columns 2048] [--steps N] [--params FILE]
                                  [--cpu-small] [--rows plain vcycle hessian refine tsdf poisson]
                                  [--reuse ROW ...] [--jobs N]

One seeded street is simulated into OUT/sim (kept when it exists with the same settings). Every
learned row runs the offline mapper (``tools/map.py``) with ground-truth poses, each row in a process
of its own (``--jobs`` of them at once):

1. ``plain``   one plain MLP decoder, no Hessian loss, no refinement
2. ``vcycle``  multi-scale V-cycle decoder, no Hessian loss, no refinement
3. ``hessian`` + the hybrid Hessian (biharmonic) loss
4. ``refine``  + the test-time mesh refinement (the full method)

and two classical baselines:

5. ``tsdf``    ray-based TSDF fusion at the mesher's voxel size, written with numpy in this file
               (projective truncated SDF along each LiDAR ray, weighted averages in a sparse voxel
               hash, marching cubes from scikit-image), i.e. VDBFusion's integration of LiDAR
               rays; Open3D's TSDF integrator takes pinhole depth images only, which would mean
               re-projecting each 360 degree scan into virtual cameras (and resampling its rays)
6. ``poisson`` screened Poisson reconstruction, only when ``import open3d`` works

Every mesh is scored against OUT/sim/gt_mesh.ply with ``metrics.evaluate_mesh`` (F-score threshold
0.1 m) inside the region that all predictions cover (``metrics.common_region``), so that parts of
the street no scan saw do not dominate completeness, ``--jobs`` meshes at once in worker processes.
Smoothness is the mean absolute curvature of the mesh at vertices where the ground truth is planar.
Writes OUT/quality.md, OUT/quality.json and OUT/quality.png (meshes side by side, coloured by
their distance to the ground truth).
"""
from __future__ import annotations

import argparse
import concurrent.futures
import contextlib
import dataclasses
import json
import math
import multiprocessing
import numbers
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from hessianforge_ros import atomic, metrics
from hessianforge_ros.config import load_config, parse_assignments
from hessianforge_ros.voxels import CellKeys

ROWS = {
    "plain": "plain MLP",
    "vcycle": "V-cycle decoder",
    "hessian": "+ Hessian loss",
    "refine": "+ refinement",
    "tsdf": "TSDF fusion (ray-based, numpy)",
    "poisson": "screened Poisson (Open3D)",
}
ORDER = list(ROWS)
TSDF_NOTE = ("ray-based projective TSDF written with numpy on the LiDAR rays, as VDBFusion integrates "
             "them (Open3D's TSDF integrator takes pinhole depth images only)")
LEARNED = {
    "plain": (["decoder.kind=plain", "loss.hessian_mode='off'"], False),
    "vcycle": (["decoder.kind=vcycle", "loss.hessian_mode='off'"], False),
    "hessian": (["decoder.kind=vcycle", "loss.hessian_mode=hybrid"], False),
    "refine": (["decoder.kind=vcycle", "loss.hessian_mode=hybrid"], True),
}
ABLATION = ["plain", "vcycle", "hessian", "refine"]
AIM_F_MARGIN = 2.0  # F-score points above the best baseline that the full method aims at
# The settings each baseline reads (run_tsdf, run_poisson); a learned row depends on all of them.
# --reuse of a baseline compares only these, so a new engine setting does not re-make it.
BASELINE_SETTINGS = {
    "tsdf": ["mesher.resolution", "mesher.block_cells", "mesher.min_component_faces",
             "sampling.min_range", "sampling.max_range"],
    "poisson": ["mesher.resolution"],
}
# Narrow networks and small batches, for quick checks on a laptop-class CPU.
CPU_SMALL = [
    "decoder.hidden_dim=32", "decoder.latent_dim=8", "octree.feature_dim=4",
    "sampling.rays_per_scan=2000", "trainer.batch_size=1024", "loss.hessian_samples=128",
]


# ---------------------------------------------------------------------------------------------
# Resource measurement


class PeakRSS:
    """Peak resident memory of this process (MB) while the block runs, sampled every 20 ms."""

    def __init__(self, period: float = 0.02):
        self.period = period
        self.peak_mb = 0.0
        self._stop = threading.Event()

    @staticmethod
    def current_mb() -> float:
        try:
            with open("/proc/self/statm") as f:
                pages = int(f.read().split()[1])
            return pages * os.sysconf("SC_PAGE_SIZE") / 2**20
        except (OSError, ValueError):
            import resource
            return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0

    def _run(self):
        while not self._stop.is_set():
            self.peak_mb = max(self.peak_mb, self.current_mb())
            self._stop.wait(self.period)

    def __enter__(self):
        self.peak_mb = self.current_mb()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak_mb = max(self.peak_mb, self.current_mb())
        return False


# ---------------------------------------------------------------------------------------------
# Simulation


def simulate(sim_dir: Path, args) -> bool:
    """Simulate the street into ``sim_dir`` unless it holds one with the same settings.

    Returns True when it simulated, False when it kept the existing sequence.
    """
    settings = {"frames": args.frames, "seed": args.seed, "noise": args.noise,
                "beams": args.beams, "columns": args.columns}
    marker = sim_dir / "bench_settings.json"
    if marker.exists() and (sim_dir / "gt_mesh.ply").exists() and (sim_dir / "scene.json").exists():
        try:
            if json.loads(marker.read_text()) == settings:
                print(f"simulation: keeping {sim_dir} (same settings)")
                return False
        except (OSError, ValueError):
            pass
    from hessianforge_ros.tools import simulate as sim_tool
    argv = ["--out", str(sim_dir), "--frames", str(args.frames), "--seed", str(args.seed),
            "--noise", str(args.noise), "--beams", str(args.beams), "--columns", str(args.columns)]
    if marker.exists():
        marker.unlink()
    rc = sim_tool.main(argv)
    if rc != 0:
        raise SystemExit(f"simulation failed with exit code {rc}")
    atomic.write_text(marker, json.dumps(settings, indent=2) + "\n")
    return True


# ---------------------------------------------------------------------------------------------
# Ray-based TSDF fusion

KEYS = CellKeys.world()  # the TSDF's voxel keys (at 5 cm voxels: +-26 km)


def _reduce(codes: np.ndarray, sdf_w: np.ndarray, w: np.ndarray):
    unique, inverse = np.unique(codes, return_inverse=True)
    return (unique, np.bincount(inverse, weights=sdf_w, minlength=len(unique)),
            np.bincount(inverse, weights=w, minlength=len(unique)))


class RayTSDF:
    """Projective truncated signed distance fusion of LiDAR rays into a sparse voxel hash.

    For every ray from the sensor origin o to the hit at range r along the unit direction d, the
    voxels whose centres c lie within ``truncation`` of the hit along the ray receive the
    projective signed distance sdf = r - d.(c - o) (positive in front of the surface), clipped to
    +-truncation, with weight 1. Each voxel keeps the sums of weight * sdf and of weight; its TSDF
    is their ratio. Voxels are addressed by packed integer keys (``voxels.CellKeys``; a sparse hash held as
    sorted arrays), merged with the running map after every few scans.
    """

    def __init__(self, voxel: float, truncation: float, min_range: float, max_range: float):
        self.voxel, self.truncation = float(voxel), float(truncation)
        self.min_range, self.max_range = float(min_range), float(max_range)
        self.codes = np.zeros(0, np.int64)
        self.sdf_w = np.zeros(0)
        self.weight = np.zeros(0)
        self._pending: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def integrate(self, points_world: np.ndarray, origin: np.ndarray, chunk: int = 20000) -> None:
        origin = np.asarray(origin, dtype=np.float64)
        delta = np.asarray(points_world, dtype=np.float64) - origin
        ranges = np.linalg.norm(delta, axis=1)
        keep = (ranges > self.min_range) & (ranges < self.max_range)
        delta, ranges = delta[keep], ranges[keep]
        dirs = delta / ranges[:, None]
        step = 0.5 * self.voxel  # half a voxel: no voxel along the band is skipped
        offsets = np.arange(-self.truncation - step, self.truncation + step + 1e-9, step)
        for start in range(0, len(ranges), chunk):
            r, d = ranges[start:start + chunk], dirs[start:start + chunk]
            t = r[:, None] + offsets[None, :]                                  # (R, S)
            x = origin + d[:, None, :] * t[..., None]                          # (R, S, 3)
            keys = np.floor(x / self.voxel).astype(np.int64)
            centres = (keys + 0.5) * self.voxel
            sdf = r[:, None] - np.einsum("rsk,rk->rs", centres - origin, d)
            valid = (sdf >= -self.truncation) & (t > 0)
            sdf = np.clip(sdf[valid], -self.truncation, self.truncation)
            codes = KEYS.pack(keys[valid])
            # one vote per (ray, voxel): samples half a voxel apart may land twice in one voxel
            ray = np.broadcast_to(np.arange(len(r))[:, None], valid.shape)[valid]
            pair = np.unique(np.stack([codes, ray], axis=1), axis=0, return_index=True)[1]
            codes, sdf = codes[pair], sdf[pair]
            self._pending.append(_reduce(codes, sdf, np.ones_like(sdf)))
        if len(self._pending) >= 8:
            self._merge()

    def _merge(self) -> None:
        if not self._pending:
            return
        parts = [(self.codes, self.sdf_w, self.weight)] + self._pending
        self._pending = []
        self.codes, self.sdf_w, self.weight = _reduce(*(np.concatenate(p) for p in zip(*parts)))

    def mesh(self, block: int = 32, min_weight: float = 1.0,
             min_component_faces: int = 0) -> trimesh.Trimesh:
        """Marching cubes (scikit-image) per block of ``block``^3 cells over observed voxels.

        A triangle is kept only when all 8 corners of its cell were observed (weight >=
        ``min_weight``), so no surface appears at the edge of the observed band.
        """
        from skimage.measure import marching_cubes

        self._merge()
        observed = self.weight >= min_weight
        codes = self.codes[observed]
        tsdf = (self.sdf_w[observed] / self.weight[observed]).astype(np.float32)
        keys = KEYS.unpack(codes)
        blocks = np.unique(np.floor_divide(keys, block), axis=0)
        grid = np.stack(np.meshgrid(*[np.arange(block + 1)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
        vertices, faces, count = [], [], 0
        for b in blocks:
            base = b * block
            gcodes = KEYS.pack(grid + base)
            pos = np.searchsorted(codes, gcodes)
            pos = np.minimum(pos, len(codes) - 1)
            hit = codes[pos] == gcodes
            values = np.where(hit, tsdf[pos], self.truncation).reshape((block + 1,) * 3)
            seen = hit.reshape((block + 1,) * 3)
            if values.min() > 0 or values.max() < 0:
                continue
            cell_ok = np.ones((block,) * 3, dtype=bool)
            for dx in (0, 1):
                for dy in (0, 1):
                    for dz in (0, 1):
                        cell_ok &= seen[dx:dx + block, dy:dy + block, dz:dz + block]
            if not cell_ok.any():
                continue
            try:
                v, f, _, _ = marching_cubes(values, level=0.0)
            except (ValueError, RuntimeError):
                continue
            cell = np.clip(np.floor(v[f].mean(axis=1)).astype(np.int64), 0, block - 1)
            f = f[cell_ok[cell[:, 0], cell[:, 1], cell[:, 2]]]
            if len(f) == 0:
                continue
            used, f = np.unique(f, return_inverse=True)
            vertices.append((v[used] + base + 0.5) * self.voxel)  # grid point i is voxel centre i
            faces.append(f.reshape(-1, 3) + count)
            count += len(used)
        if not faces:
            return trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64), process=False)
        mesh = trimesh.Trimesh(np.vstack(vertices), np.vstack(faces), process=False)
        mesh.merge_vertices()
        mesh.update_faces(mesh.nondegenerate_faces())
        mesh.remove_unreferenced_vertices()
        if min_component_faces > 0 and len(mesh.faces):
            labels = trimesh.graph.connected_component_labels(mesh.face_adjacency, len(mesh.faces))
            sizes = np.bincount(labels)
            mesh.update_faces(sizes[labels] >= min_component_faces)
            mesh.remove_unreferenced_vertices()
        return mesh


def world_scans(sim_dir: Path, frames: int | None = None):
    """(points in the world frame, sensor origin) of each scan, with ground-truth poses."""
    from hessianforge_ros.datasets.kitti import KittiSequence
    seq = KittiSequence(sim_dir)
    count = len(seq) if frames is None else min(frames, len(seq))
    for i in range(count):
        frame = seq[i]
        pose = frame.pose
        yield frame.points.astype(np.float64) @ pose[:3, :3].T + pose[:3, 3], pose[:3, 3].copy()


def run_tsdf(sim_dir: Path, cfg, row_dir: Path) -> tuple[trimesh.Trimesh, dict]:
    voxel = cfg.mesher.resolution
    tsdf = RayTSDF(voxel, truncation=3.0 * voxel, min_range=cfg.sampling.min_range,
                   max_range=cfg.sampling.max_range)
    for points, origin in world_scans(sim_dir):
        tsdf.integrate(points, origin)
    mesh = tsdf.mesh(block=cfg.mesher.block_cells, min_component_faces=cfg.mesher.min_component_faces)
    info = {"voxel_m": voxel, "truncation_m": 3.0 * voxel, "voxels": int(len(tsdf.codes)),
            "note": TSDF_NOTE}
    return mesh, info


def run_poisson(sim_dir: Path, cfg, row_dir: Path) -> tuple[trimesh.Trimesh, dict]:
    import open3d as o3d  # only reached when the import works
    pts, normals = [], []
    for points, origin in world_scans(sim_dir):
        pts.append(points)
        normals.append(origin[None, :] - points)  # orient normals towards the sensor
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.vstack(pts)))
    cloud = cloud.voxel_down_sample(cfg.mesher.resolution / 2)
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * cfg.mesher.resolution, max_nn=30))
    sensor_dirs = np.vstack(normals)
    tree = cKDTree(np.vstack(pts))
    _, idx = tree.query(np.asarray(cloud.points), k=1)
    n = np.asarray(cloud.normals)
    flip = np.einsum("ij,ij->i", n, sensor_dirs[idx]) < 0
    n[flip] *= -1
    cloud.normals = o3d.utility.Vector3dVector(n)
    mesh, density = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(cloud, depth=11)
    density = np.asarray(density)
    mesh.remove_vertices_by_mask(density < np.quantile(density, 0.05))
    out = trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.triangles), process=False)
    return out, {"depth": 11, "density_quantile_removed": 0.05}


# ---------------------------------------------------------------------------------------------
# Learned rows


def _load_row_mesh(row_dir: Path) -> trimesh.Trimesh:
    """A row's mesh.ply; an empty mesh (no surface found) is reported as a row, not an error."""
    try:
        return metrics.load_mesh(row_dir / "mesh.ply")
    except metrics.EvalInputError:
        return trimesh.Trimesh()


def run_learned(name: str, sim_dir: Path, row_dir: Path, args) -> tuple[int, dict]:
    """Map the sequence into ``row_dir`` (mesh.ply, run.json); returns the mesh's face count and
    the row's info (the mesh itself is read once, by the evaluation)."""
    from hessianforge_ros.tools import map as map_tool
    sets, refine = LEARNED[name]
    sets = (CPU_SMALL if args.cpu_small else []) + sets + ["refine.enabled=" + ("true" if refine else "false")]
    argv = [str(sim_dir), "--poses", "gt", "--out", str(row_dir), "--params", str(args.params)]
    if args.steps is not None:
        argv += ["--steps", str(args.steps)]
    for item in sets:
        argv += ["--set", item]
    if not refine:
        argv.append("--no-refine")
    rc = map_tool.main(argv)
    if rc != 0:
        raise RuntimeError(f"map exited with code {rc}")
    run = json.loads((row_dir / "run.json").read_text())
    return int(run["mesh"]["faces"]), {"map_args": argv[1:], "timing": run.get("timing"), "steps": run.get("steps"),
                  "octree_mb": run.get("octree_mb"), "peak_gpu_mb": run.get("peak_gpu_mb"),
                  "training": training_health(run)}


def training_health(run: dict) -> dict:
    """The largest per-scan BCE and gradient norm of a ``map`` run, the first tenth of the scans
    (the field's start-up) left out: a diverging run stands out here (steady BCE ~0.53)."""
    maxima = run.get("scan_loss_max") or {}
    bce = maxima.get("bce") or []
    start = len(bce) // 10
    tail = [(v, i) for i, v in enumerate(bce) if i >= start and v is not None]
    if not tail:
        return {}
    worst, at = max(tail)
    norms = [v for v in (maxima.get("grad_norm") or [])[start:] if v is not None]
    return {"bce_max": worst, "bce_max_scan": at, "grad_norm_max": max(norms) if norms else None,
            "from_scan": start}


def refine_row(hessian_mesh: trimesh.Trimesh, cfg, row_dir: Path, hessian_row: dict):
    """Row 4 refines row 3's mesh (the same trained field), so the row isolates the refinement
    instead of also measuring a second, slightly different training run."""
    from hessianforge_ros.refine import refine_mesh
    vertices, info = refine_mesh(hessian_mesh.vertices, hessian_mesh.faces, cfg.refine)
    mesh = trimesh.Trimesh(vertices, hessian_mesh.faces, process=False)
    atomic.export_mesh(mesh, row_dir / "mesh.ply")
    info = {k: v for k, v in info.items() if isinstance(v, (int, float, str))}
    info["training_s_of_row_3"] = hessian_row.get("time_s")
    return mesh, info


def crop_mesh(mesh: trimesh.Trimesh, region) -> trimesh.Trimesh:
    """The faces of ``mesh`` with a vertex inside ``region`` (the metrics crop the points exactly)."""
    inside = region.contains(np.asarray(mesh.vertices))
    keep = inside[np.asarray(mesh.faces)].any(axis=1)
    out = trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.faces)[keep], process=False)
    out.remove_unreferenced_vertices()
    return out


def region_samples(gt: trimesh.Trimesh, region, spacing: float, seed: int,
                   batch: int = 2_000_000) -> np.ndarray:
    """Points sampled uniformly by area on the GT, kept inside ``region``.

    The density is 1.5 points per ``spacing``^2 (the metrics' down-sampling voxel), over the whole
    GT; sampling runs in batches so that only the points inside the region are held.
    """
    total = int(math.ceil(1.5 * gt.area / spacing**2))
    kept, done, k = [], 0, 0
    while done < total:
        n = min(batch, total - done)
        pts = metrics.sample_mesh(gt, n, seed=seed + 1000 * k)
        kept.append(pts[region.contains(pts)])
        done += n
        k += 1
    return np.vstack(kept)


def evaluate_row(mesh: trimesh.Trimesh, gt: trimesh.Trimesh, gt_points: np.ndarray, region, ecfg,
                 eval_samples: int, surfaces: tuple[np.ndarray, np.ndarray] | None = None) -> dict:
    """Score a row's ``mesh`` inside the common ``region`` (run in a worker process).

    Args: gt the ground-truth mesh (for the flat-ground mask); gt_points (G,3) its samples inside
    the region; ecfg the metrics' settings; eval_samples the least number of points sampled on the
    cropped prediction; surfaces, from :func:`surface_points`, to score each kind of surface too.
    Returns the row's metrics (accuracy ... F, smoothness over the flat ground truth, counts, and
    ``by_surface``: {kind: {gt_share, accuracy_cm, completeness_cm, precision, recall}}), or
    ``{"reason": ...}`` when the evaluation fails.
    """
    cropped = crop_mesh(mesh, region)
    n_samples = max(eval_samples, int(math.ceil(1.5 * cropped.area / ecfg.down_sample**2)))
    mcfg = dataclasses.replace(ecfg, samples=n_samples)
    try:
        pred_points, gt_kept = metrics.prepare_points(cropped, gt_points, mcfg, region)
        d_pred, d_gt = metrics.nearest_distances(pred_points, gt_kept)
        result = metrics.metrics_from_distances(d_pred, d_gt, mcfg).to_dict()
    except ValueError as exc:
        return {"reason": str(exc)}
    if surfaces is not None:
        result["by_surface"] = by_surface(pred_points, gt_kept, d_pred, d_gt, surfaces, mcfg)
    verts = np.asarray(mesh.vertices)
    flat = metrics.flat_region_mask(verts, gt) & region.contains(verts)
    result.update(eval_samples=n_samples, smoothness=metrics.mean_abs_curvature(mesh, flat),
                  flat_vertices=int(flat.sum()))
    return result


SURFACES = ["road", "sidewalks", "buildings", "cars", "trees", "poles"]


def surface_points(sim_dir: Path, spacing: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Points spread over each kind of the simulated street's surface, to give any point the kind
    of its nearest one: ``(K, 3)`` float32 (about one per ``spacing``^2, m) and ``(K,)`` int8
    indices into SURFACES. The ground splits at half the curb height: road below, sidewalks (with
    the curbs' upper half) above."""
    from hessianforge_ros.simulation.street import StreetConfig, street_parts
    street = StreetConfig(**json.loads((sim_dir / "scene.json").read_text())["street"])
    points, kinds = [], []
    for name, part in street_parts(street).items():
        p = metrics.sample_mesh(part, max(1, int(math.ceil(part.area / spacing**2))), seed=2)
        if name == "ground":
            k = np.where(p[:, 2] > street.curb_height / 2, SURFACES.index("sidewalks"), SURFACES.index("road"))
        else:
            k = np.full(len(p), SURFACES.index(name))
        points.append(p.astype(np.float32))
        kinds.append(k.astype(np.int8))
    return np.concatenate(points), np.concatenate(kinds)


def by_surface(pred_points: np.ndarray, gt_points: np.ndarray, d_pred: np.ndarray, d_gt: np.ndarray,
               surfaces: tuple[np.ndarray, np.ndarray], ecfg) -> dict[str, dict]:
    """The metrics of each kind of surface: prediction points (P,3) and their distances (P,) count
    for the kind of surface nearest to them, GT points (G,3) and theirs (G,) for their own.
    gt_share is the kind's share of the GT points."""
    points, kinds = surfaces
    tree = cKDTree(points)
    k_pred, k_gt = (kinds[tree.query(p, k=1, workers=-1)[1]] for p in (pred_points, gt_points))
    out = {}
    for i, name in enumerate(SURFACES):
        on_pred, on_gt = k_pred == i, k_gt == i
        if on_pred.any() and on_gt.any():
            m = metrics.metrics_from_distances(d_pred[on_pred], d_gt[on_gt], ecfg)
            out[name] = {"gt_share": float(on_gt.mean()), "accuracy_cm": m.accuracy_cm,
                         "completeness_cm": m.completeness_cm, "precision": m.precision,
                         "recall": m.recall}
    return out


def evaluate_rows(meshes: dict[str, trimesh.Trimesh], gt: trimesh.Trimesh, gt_points: np.ndarray,
                  region, ecfg, args, surfaces=None) -> dict[str, dict]:
    """:func:`evaluate_row` for each of the rows' ``meshes``, ``args.jobs`` at a time in worker
    processes (a 4M-face mesh pickles in well under a second; reading its PLY again takes
    seconds); results in the order of ``meshes``."""
    ctx = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(max_workers=args.jobs, mp_context=ctx) as pool:
        futures = {name: pool.submit(evaluate_row, mesh, gt, gt_points, region, ecfg, args.eval_samples,
                                     surfaces)
                   for name, mesh in meshes.items()}
        results = {}
        for name, future in futures.items():
            results[name] = future.result()
            print(f"row {name}: evaluated", flush=True)
    return results


# ---------------------------------------------------------------------------------------------
# Reporting


COLUMNS = [("accuracy_cm", "Acc. (cm)", 2), ("completeness_cm", "Comp. (cm)", 2),
           ("chamfer_l1_m", "Chamfer-L1 (m)", 4), ("precision", "Prec. (%)", 1),
           ("recall", "Rec. (%)", 1), ("f_score", "F (%)", 1),
           ("smoothness", "Smooth. (1/m)", 3), ("time_s", "Time (s)", 1),
           ("peak_mb", "Peak mem (MB)", 0)]


def _finite(value) -> bool:
    return isinstance(value, numbers.Real) and math.isfinite(value)


def _fmt(value, digits):
    if not _finite(value):
        return "n/a"
    return f"{value:.{digits}f}"


def table(rows: list[dict]) -> str:
    head = "| # | Method | " + " | ".join(c[1] for c in COLUMNS) + " |"
    sep = "|---|---|" + "---:|" * len(COLUMNS)
    lines = [head, sep]
    for r in rows:
        if r.get("skipped"):
            lines.append(f"| {r['index']} | {r['label']} | " + " | ".join("skipped" for _ in COLUMNS) + " |")
            continue
        lines.append(f"| {r['index']} | {r['label']} | "
                     + " | ".join(_fmt(r.get(key), d) for key, _, d in COLUMNS) + " |")
    return "\n".join(lines)


def surface_table(rows: list[dict]) -> str:
    """Accuracy (cm) / recall (%) of each row on each kind of surface (rows scored per surface)."""
    scored = [r for r in rows if r.get("by_surface")]
    if not scored:
        return ""
    share = {k: v["gt_share"] for k, v in scored[0]["by_surface"].items()}
    kinds = [k for k in SURFACES if k in share]
    lines = ["| # | Method | " + " | ".join(f"{k} ({100 * share[k]:.1f} %)" for k in kinds) + " |",
             "|---|---|" + "---:|" * len(kinds)]
    for r in scored:
        cells = [f"{_fmt(s['accuracy_cm'], 2)} / {_fmt(s['recall'], 1)}" if (s := r["by_surface"].get(k)) else "n/a"
                 for k in kinds]
        lines.append(f"| {r['index']} | {r['label']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def comparisons(rows: dict[str, dict]) -> list[dict]:
    """The issue's targets, each {what, before, after, met, verdict}: every ablation row lowers
    Chamfer-L1; the full method's F-score is at least the TSDF's, and aims at AIM_F_MARGIN points
    above the best baseline's; its flat ground is smoother than every baseline's. ``rows`` holds
    the rows that were made (not skipped)."""
    out = []

    def add(what, before, after, met, words=("improved", "did NOT improve")):
        out.append({"what": what, "before": before, "after": after, "met": bool(met),
                    "verdict": words[0] if met else words[1]})

    done = [n for n in ABLATION if n in rows]
    for prev, cur in zip(done, done[1:]):
        a, b = rows[prev]["chamfer_l1_m"], rows[cur]["chamfer_l1_m"]
        add(f"{ROWS[cur]} vs {ROWS[prev]}: Chamfer-L1", a, b, b < a)
    baselines = [n for n in BASELINE_SETTINGS if n in rows]
    if "refine" not in rows or not baselines:
        return out
    full = rows["refine"]
    if "tsdf" in rows:
        add("full method vs TSDF: F-score", rows["tsdf"]["f_score"], full["f_score"],
            full["f_score"] >= rows["tsdf"]["f_score"], ("met", "NOT met"))
    best = max(baselines, key=lambda n: rows[n]["f_score"])
    add(f"full method vs the best baseline ({ROWS[best]}): F-score, aim +{AIM_F_MARGIN:g} points",
        rows[best]["f_score"], full["f_score"], full["f_score"] >= rows[best]["f_score"] + AIM_F_MARGIN,
        ("aim met", "aim NOT met"))
    curved = [n for n in baselines if _finite(rows[n].get("smoothness"))]
    if curved and _finite(full.get("smoothness")):
        smoothest = min(curved, key=lambda n: rows[n]["smoothness"])
        add(f"full method vs the smoothest baseline ({ROWS[smoothest]}): flat-ground curvature (1/m)",
            rows[smoothest]["smoothness"], full["smoothness"], full["smoothness"] < rows[smoothest]["smoothness"],
            ("smoother: met", "NOT smoother"))
    return out


def _json_safe(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, (np.floating, np.integer)):
        return _json_safe(value.item())
    return value


# ---------------------------------------------------------------------------------------------
# One row per process


# The rows, most expensive first (so that two workers finish close together); ``refine`` runs in a
# worker only when row 3 is not in the run (it then trains its own field).
BY_COST = ["hessian", "refine", "vcycle", "plain", "poisson", "tsdf"]


@contextlib.contextmanager
def _output_to(log: Path | None):
    """Send this process's stdout and stderr (progress bars included) to ``log``, or leave them."""
    if log is None:
        yield
        return
    with open(log, "w", buffering=1) as f, contextlib.redirect_stdout(f), contextlib.redirect_stderr(f):
        yield


def make_row(name: str, sim_dir: Path, row_dir: Path, args, cfg, log: Path | None = None) -> dict:
    """Compute row ``name`` in this process and write ``row_dir``/mesh.ply (``refine`` trains its
    own field here; :func:`main` refines row 3's mesh instead when it has one). Returns time_s,
    peak_mb (this process, which runs only this row), rss_start_mb, info and faces. Run in a
    fresh process per row by :func:`make_rows`."""
    row_dir.mkdir(parents=True, exist_ok=True)
    if log is None:
        print(f"\n=== row {ORDER.index(name) + 1}: {ROWS[name]} ===", flush=True)
    with _output_to(log):
        rss_start = PeakRSS.current_mb()
        t0 = time.perf_counter()
        with PeakRSS() as mem:
            if name in LEARNED:
                faces, info = run_learned(name, sim_dir, row_dir, args)
            else:
                run = run_tsdf if name == "tsdf" else run_poisson
                mesh, info = run(sim_dir, cfg, row_dir)
                faces = int(len(mesh.faces))
        time_s = time.perf_counter() - t0
        if name not in LEARNED:
            atomic.export_mesh(mesh, row_dir / "mesh.ply")
    return {"time_s": time_s, "peak_mb": mem.peak_mb, "rss_start_mb": rss_start, "info": info,
            "faces": faces}


def make_rows(todo: list[str], sim_dir: Path, out: Path, args, cfg) -> dict[str, dict]:
    """:func:`make_row` for each of ``todo``, each in its own process, ``args.jobs`` at a time
    (with more than one, each row's output goes to its row folder's row.log)."""
    results = {}
    order = [n for n in BY_COST if n in todo] if args.jobs > 1 else todo
    ctx = multiprocessing.get_context("spawn")  # no state shared with this process (threads, torch)
    with concurrent.futures.ProcessPoolExecutor(max_workers=args.jobs, mp_context=ctx,
                                                max_tasks_per_child=1) as pool:
        futures = {}
        for name in order:
            row_dir = out / "rows" / name
            log = row_dir / "row.log" if args.jobs > 1 else None
            if log:
                print(f"row {ORDER.index(name) + 1} ({ROWS[name]}): queued, output in {log}", flush=True)
            futures[pool.submit(make_row, name, sim_dir, row_dir, args, cfg, log)] = name
        for future in concurrent.futures.as_completed(futures):
            name = futures[future]
            results[name] = future.result()
            r = results[name]
            print(f"row {name}: {r['faces']} faces, {r['time_s']:.1f} s, peak {r['peak_mb']:.0f} MB",
                  flush=True)
    return results


# ---------------------------------------------------------------------------------------------
# Main


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("out/bench"), help="output folder")
    p.add_argument("--frames", type=int, default=100, help="scans of the simulated street")
    p.add_argument("--seed", type=int, default=0, help="street and noise seed")
    p.add_argument("--noise", type=float, default=0.02, help="range noise std (m)")
    p.add_argument("--beams", type=int, default=64, help="LiDAR beams")
    p.add_argument("--columns", type=int, default=2048, help="firings per revolution")
    p.add_argument("--steps", type=int, default=None, help="optimiser steps per scan (default: params)")
    p.add_argument("--params", type=Path, default=Path("params/default.yaml"), help="params YAML")
    p.add_argument("--cpu-small", action="store_true",
                   help="narrow MLPs, few rays and small batches (quick checks on a CPU): "
                        + " ".join(CPU_SMALL))
    p.add_argument("--rows", nargs="+", default=ORDER, metavar="ROW",
                   help=f"subset of rows, by name or number 1-6: {' '.join(ORDER)}")
    p.add_argument("--reuse", nargs="*", default=[], metavar="ROW",
                   help="rows (names or numbers) whose mesh, time and memory are taken from the "
                        "previous run in --out instead of being recomputed (e.g. keep the baselines "
                        "while changing the method); needs the same simulation settings")
    p.add_argument("--jobs", type=int, default=1,
                   help="rows computed (then evaluated) at once, each in its own process (one "
                        "core each at trainer.torch_threads 1); row times then include the sharing")
    p.add_argument("--eval-samples", type=int, default=1_000_000,
                   help="points sampled on each mesh and on the ground truth for the metrics")
    return p.parse_args(argv)


def _select_rows(items) -> list[str]:
    chosen = set()
    for item in items:
        for part in str(item).split(","):
            part = part.strip()
            if not part:
                continue
            if part.isdigit() and 1 <= int(part) <= len(ORDER):
                chosen.add(ORDER[int(part) - 1])
            elif part in ROWS:
                chosen.add(part)
            else:
                raise SystemExit(f"--rows: unknown row {part!r}; choose from {ORDER} or 1-{len(ORDER)}")
    return [n for n in ORDER if n in chosen]


def _previous_rows(out: Path, names: list[str], simulated: bool, settings: dict) -> dict[str, dict]:
    """The rows ``names`` of the previous run's quality.json in ``out`` (for ``--reuse``); refused
    when that run used other ``settings`` (the keys of :func:`_run_settings`; for a baseline, those
    of ``BASELINE_SETTINGS`` alone)."""
    if not names:
        return {}
    if simulated:
        raise SystemExit("--reuse: the simulation was just (re)made, so the previous rows do not "
                         "belong to it")
    path = out / "quality.json"
    try:
        previous = json.loads(path.read_text())
        old = {r["name"]: r for r in previous["rows"]}
    except (OSError, ValueError, KeyError) as exc:
        raise SystemExit(f"--reuse: cannot read the previous rows from {path}: {exc}")
    before, now = _dotted(previous["settings"]), _dotted(settings)
    for name in names:
        keys = now if name not in BASELINE_SETTINGS else [f"config.{k}" for k in BASELINE_SETTINGS[name]]
        differ = {k: (before.get(k), now.get(k)) for k in keys if before.get(k) != now.get(k)}
        if differ:
            raise SystemExit(f"--reuse: row {name} of the previous run used other settings (previous, "
                             "now): " + ", ".join(f"{k} {a!r} vs {b!r}" for k, (a, b) in differ.items()))
    missing = [n for n in names if n not in old or old[n].get("skipped")
               or not (out / "rows" / n / "mesh.ply").exists()]
    if missing:
        raise SystemExit(f"--reuse: no previous mesh for row(s) {' '.join(missing)} in {out}")
    return {n: old[n] for n in names}


def _dotted(settings: dict, prefix: str = "") -> dict:
    """Nested settings flattened to dotted keys ({"config": {"loss": {"x": 1}}} -> {"config.loss.x": 1})."""
    flat = {}
    for key, value in settings.items():
        if isinstance(value, dict):
            flat.update(_dotted(value, f"{prefix}{key}."))
        else:
            flat[prefix + key] = value
    return flat


def _run_settings(args, cfg) -> dict:
    """What a learned or baseline row depends on besides the simulation (quality.json keys),
    including every resolved setting, so that an edited params file or a changed default in the
    code refuses ``--reuse`` of a learned row (as JSON values, which is how the previous run's are
    read back)."""
    return {"steps_per_scan": args.steps, "params": str(args.params), "cpu_small": args.cpu_small,
            "mesher_resolution_m": cfg.mesher.resolution,
            "config": json.loads(json.dumps(dataclasses.asdict(cfg)))}


def main(argv=None) -> int:
    args = parse_args(argv)
    names = _select_rows(args.rows)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    sim_dir = out / "sim"
    t_start = time.perf_counter()
    t0 = time.perf_counter()
    simulated = simulate(sim_dir, args)
    sim_s = time.perf_counter() - t0

    cfg = load_config(args.params, overrides=parse_assignments(CPU_SMALL if args.cpu_small else []))
    gt = metrics.load_mesh(sim_dir / "gt_mesh.ply")
    print(f"TSDF row: {TSDF_NOTE}")

    reuse = [n for n in (_select_rows(args.reuse) if args.reuse else []) if n in names]
    previous = _previous_rows(out, reuse, simulated, _run_settings(args, cfg))
    rows = {n: {"name": n, "label": ROWS[n], "index": ORDER.index(n) + 1} for n in names}
    for name in previous:
        rows[name].update({k: previous[name].get(k) for k in ("time_s", "peak_mb", "rss_start_mb", "info", "faces")},
                          reused=True)
        print(f"row {name}: reused from the previous run ({rows[name]['faces']} faces)")
    if "poisson" in names and "poisson" not in previous:
        try:
            import open3d  # noqa: F401
        except ImportError as exc:
            rows["poisson"].update(skipped=True, reason=f"open3d cannot be imported ({exc}); it is "
                                                        "in requirements-bench.txt, which make bench-quality installs")
            print(f"row poisson: skipped: {rows['poisson']['reason']}")
    # row 4 refines row 3's mesh; without row 3 in this run it trains its own field
    alone = "hessian" not in names
    todo = [n for n in names if n not in previous and not rows[n].get("skipped")
            and (n != "refine" or alone)]
    for name, result in make_rows(todo, sim_dir, out, args, cfg).items():
        rows[name].update(result)
    meshes: dict[str, trimesh.Trimesh] = {}
    for name in names:
        row = rows[name]
        if name == "refine" and name not in todo and name not in previous:
            if "hessian" not in meshes:
                row.update(skipped=True, reason="row 3, whose mesh it refines, has no mesh")
                continue
            print(f"\n=== row {row['index']}: {row['label']} ===", flush=True)
            t0 = time.perf_counter()
            with PeakRSS() as mem:
                mesh, info = refine_row(meshes["hessian"], cfg, out / "rows" / name, rows["hessian"])
            row.update(time_s=time.perf_counter() - t0, peak_mb=mem.peak_mb, info=info,
                       faces=int(len(mesh.faces)))
        elif row.get("skipped"):
            continue
        else:
            mesh = _load_row_mesh(out / "rows" / name)
        if len(mesh.faces) == 0:
            row.update(skipped=True, reason="empty mesh")
            print(f"row {name}: empty mesh")
            continue
        meshes[name] = mesh

    if not meshes:
        print("no mesh to evaluate", file=sys.stderr)
        return 1

    # common region over the predictions
    t0 = time.perf_counter()
    samples = {n: metrics.coverage_samples(m) for n, m in meshes.items()}
    region = metrics.common_region(list(samples.values()))
    print(f"\ncommon region: {len(region.codes)} voxels of {region.voxel} m "
          f"(~{len(region.codes) * region.voxel**2:.0f} m^2 of surface)")
    ecfg = metrics.EvalConfig(threshold=0.1, samples=args.eval_samples, gt_samples=args.eval_samples)
    gt_points = region_samples(gt, region, ecfg.down_sample, seed=ecfg.seed + 1)
    print(f"ground truth: {len(gt_points)} points sampled inside the region", flush=True)
    gt_tree = cKDTree(gt_points)  # for the error figure, built once
    panels = []
    surfaces = surface_points(sim_dir)
    for name, result in evaluate_rows(meshes, gt, gt_points, region, ecfg, args, surfaces).items():
        row = rows[name]
        if "reason" in result:
            row.update(skipped=True, reason=f"evaluation failed: {result['reason']}")
            print(f"row {name}: {row['reason']}")
            continue
        row.update(result)
        pts = samples[name][region.contains(samples[name])]
        err, _ = gt_tree.query(pts, k=1, workers=-1)
        panels.append((row["label"], pts, err))
    eval_s = time.perf_counter() - t0

    ordered = [rows[n] for n in names]
    text = table(ordered)
    comps = comparisons({n: r for n, r in rows.items() if not r.get("skipped")})
    lines = []
    for c in comps:
        lines.append(f"- {c['what']}: {_fmt(c['before'], 4)} -> {_fmt(c['after'], 4)}: {c['verdict']}")
    for r in ordered:
        health = (r.get("info") or {}).get("training")
        if health:
            lines.append(f"- row {r['index']} ({r['label']}) training, from scan {health['from_scan']}: "
                         f"largest per-scan BCE {health['bce_max']:.3f} (scan {health['bce_max_scan']}), "
                         f"largest gradient norm before clipping {_fmt(health['grad_norm_max'], 3)}")
    lines += [f"- row {r['index']} ({r['label']}): peak GPU memory {r['info']['peak_gpu_mb']:.0f} MB "
              "(the table's column is resident memory)"
              for r in ordered if (r.get("info") or {}).get("peak_gpu_mb") is not None]
    skipped = [f"- row {r['index']} ({r['label']}) skipped: {r['reason']}" for r in ordered if r.get("skipped")]
    skipped += [f"- row {r['index']} ({r['label']}): mesh, time and memory reused from an earlier run "
                "(`--reuse`)" for r in ordered if r.get("reused")]
    total_s = time.perf_counter() - t_start

    surface_text = surface_table(ordered)
    print("\n" + text)
    if surface_text:
        print("\nper kind of surface (share of the GT points), accuracy cm / recall %:\n" + surface_text)
    print("\n".join(lines))
    for s in skipped:
        print(s)
    print(f"\nsimulation {sim_s:.1f} s ({'new' if simulated else 'kept'}), evaluation {eval_s:.1f} s, "
          f"total {total_s:.1f} s")

    settings = {"frames": args.frames, "seed": args.seed, "noise_m": args.noise, "beams": args.beams,
                "columns": args.columns, **_run_settings(args, cfg),
                "cpu_small_overrides": CPU_SMALL if args.cpu_small else [], "eval": ecfg.to_dict(),
                "common_region_voxel_m": region.voxel, "common_region_voxels": int(len(region.codes))}
    md = ["# Reconstruction quality on a simulated street", "",
          f"Street seed {args.seed}, {args.frames} scans ({args.beams} beams x {args.columns} columns), "
          f"{100 * args.noise:.0f} cm range noise, ground-truth poses, params `{args.params}`"
          + (", `--cpu-small`" if args.cpu_small else "")
          + (f", {args.steps} steps per scan" if args.steps is not None else "") + ".",
          "", "Metrics against the ground-truth mesh inside the region every prediction covers "
          f"({len(region.codes)} voxels of {region.voxel} m); F-score threshold {ecfg.threshold} m. "
          "Smoothness: mean absolute mean curvature at mesh vertices where the ground truth is planar "
          "(lower is smoother). Time: wall time of the row; peak memory: peak resident memory of "
          "the row's own process" + (f" ({args.jobs} rows ran at once, sharing the CPU)" if args.jobs > 1 else "")
          + ".", "",
          "Row 5 is a ray-based projective TSDF written with numpy on the LiDAR rays at the "
          f"mesher's voxel size ({cfg.mesher.resolution} m, truncation 3 voxels), meshed with "
          "scikit-image marching cubes: VDBFusion's way of fusing LiDAR rays (Open3D's TSDF "
          "integrator takes pinhole depth images only, so each scan would have to be re-projected "
          "into virtual cameras).", "",
          text, "", *lines, *skipped, "",
          *(["Per kind of surface (its share of the ground-truth points): accuracy (cm) / recall (%). "
              "A prediction point counts for the kind of surface nearest to it.", "", surface_text, ""]
            if surface_text else []),
          f"Simulation {sim_s:.1f} s, evaluation {eval_s:.1f} s, total {total_s:.1f} s.", ""]
    result = {"settings": settings, "rows": [_json_safe(r) for r in ordered],
              "comparisons": _json_safe(comps),
              "timing": {"simulation_s": sim_s, "evaluation_s": eval_s, "total_s": total_s}}
    atomic.write_text(out / "quality.md", "\n".join(md))
    atomic.write_text(out / "quality.json", json.dumps(_json_safe(result), indent=2) + "\n")
    if panels:
        metrics.render_meshes_side_by_side(panels, out / "quality.png", max_error=0.1,
                                           title="distance to ground truth (common region)")
    print(f"wrote {out / 'quality.md'}, {out / 'quality.json'}" + (f", {out / 'quality.png'}" if panels else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
