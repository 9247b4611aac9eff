"""The classical baselines: a ray-based TSDF fusion written here with numpy (VDBFusion's way of
integrating LiDAR rays) and screened Poisson reconstruction (Open3D).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from hessianforge_ros.voxels import CellKeys

TSDF_NOTE = ("ray-based projective TSDF written with numpy on the LiDAR rays, as VDBFusion integrates "
             "them (Open3D's TSDF integrator takes pinhole depth images only)")


@dataclass(frozen=True)
class PoissonInputs:
    """Screened Poisson's own settings, the same whatever the mapper's. They once followed
    ``mesher.resolution``; at the offline settings' 0.05 m grid (hits down-sampled to 0.025 m,
    normals within 0.15 m) the sparse far rings got poor normals: on the hills' scans F whole 78.2
    against 89.4 % here, 1,493 against 321 m² off the ground truth (docs/scenes.md)."""
    voxel: float = 0.05  # the hits are down-sampled to one per cube of this edge (m)
    normal_radius: float = 0.3  # normals by PCA of the neighbours within this radius (m), at most 30
    depth: int = 11  # Poisson octree depth
    density_quantile: float = 0.05  # vertices of the lowest density quantile are removed


POISSON = PoissonInputs()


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
    """Screened Poisson over every hit of the scans, normals turned towards the sensor, with the
    inputs of ``POISSON`` (``cfg`` is taken as ``run_tsdf`` takes it, and not read)."""
    import open3d as o3d  # only reached when the import works
    pts, normals = [], []
    for points, origin in world_scans(sim_dir):
        pts.append(points)
        normals.append(origin[None, :] - points)  # orient normals towards the sensor
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.vstack(pts)))
    cloud = cloud.voxel_down_sample(POISSON.voxel)
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=POISSON.normal_radius, max_nn=30))
    sensor_dirs = np.vstack(normals)
    tree = cKDTree(np.vstack(pts))
    _, idx = tree.query(np.asarray(cloud.points), k=1)
    n = np.asarray(cloud.normals)
    flip = np.einsum("ij,ij->i", n, sensor_dirs[idx]) < 0
    n[flip] *= -1
    cloud.normals = o3d.utility.Vector3dVector(n)
    mesh, density = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(cloud, depth=POISSON.depth)
    density = np.asarray(density)
    mesh.remove_vertices_by_mask(density < np.quantile(density, POISSON.density_quantile))
    out = trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.triangles), process=False)
    return out, dataclasses.asdict(POISSON)
