"""Rows of the quality table: the settings of each, making the learned rows (the offline mapper in
a process of its own, ``--jobs`` at once) and the refinement row, and reusing earlier ones.
"""
from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import json
import multiprocessing
import os
import threading
import time
from pathlib import Path

import trimesh

from hessianforge_ros import atomic, metrics
from hessianforge_ros.runtime import available_cores
from .baselines import POISSON, run_poisson, run_tsdf


ROWS = {
    "plain": "plain MLP",
    "vcycle": "V-cycle decoder",
    "hessian": "+ Hessian loss",
    "refine": "+ refinement",
    "tsdf": "TSDF fusion (ray-based, numpy)",
    "poisson": "screened Poisson (Open3D)",
}


ORDER = list(ROWS)




LEARNED = {
    "plain": (["decoder.kind=plain", "loss.hessian_mode='off'"], False),
    "vcycle": (["decoder.kind=vcycle", "loss.hessian_mode='off'"], False),
    "hessian": (["decoder.kind=vcycle", "loss.hessian_mode=hybrid"], False),
    "refine": (["decoder.kind=vcycle", "loss.hessian_mode=hybrid"], True),
}


ABLATION = ["plain", "vcycle", "hessian", "refine"]


AIM_F_MARGIN = 2.0  # F-score points above the best baseline that the full method aims at


# The settings each baseline reads (run_tsdf, run_poisson; keys of run_settings); a learned row
# depends on all of them. --reuse of a baseline compares only these, so a new engine setting does
# not re-make it.
BASELINE_SETTINGS = {
    "tsdf": [f"config.{k}" for k in ["mesher.resolution", "mesher.block_cells",
                                     "mesher.min_component_faces", "sampling.min_range",
                                     "sampling.max_range"]],
    "poisson": [f"poisson.{f.name}" for f in dataclasses.fields(POISSON)],
}


# Narrow networks and small batches, for quick checks on a laptop-class CPU.
CPU_SMALL = [
    "decoder.hidden_dim=32", "decoder.latent_dim=8", "octree.feature_dim=4",
    "sampling.rays_per_scan=2000", "trainer.batch_size=1024", "loss.hessian_samples=128",
]


def overrides(args) -> list[str]:
    """The KEY=VALUE settings every row reads over the params file: ``--cpu-small``'s, then ``--set``."""
    return (CPU_SMALL if args.cpu_small else []) + list(args.set)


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


def simulate(sim_dir: Path, args) -> bool:
    """Simulate the scene (``args.scene``, default the street) into ``sim_dir`` unless it holds
    one with the same settings.

    Returns True when it simulated, False when it kept the existing sequence.
    """
    scene = getattr(args, "scene", "street")
    settings = {"frames": args.frames, "seed": args.seed, "noise": args.noise,
                "beams": args.beams, "columns": args.columns, **({"scene": scene} if scene != "street" else {})}
    marker = sim_dir / "bench_settings.json"
    if marker.exists() and (sim_dir / "gt_mesh.ply").exists() and (sim_dir / "scene.json").exists():
        try:
            if json.loads(marker.read_text()) == settings:
                print(f"simulation: keeping {sim_dir} (same settings)")
                return False
        except (OSError, ValueError):
            pass
    from hessianforge_ros.tools import simulate as sim_tool
    argv = ["--out", str(sim_dir), "--scene", scene, "--frames", str(args.frames), "--seed", str(args.seed),
            "--noise", str(args.noise), "--beams", str(args.beams), "--columns", str(args.columns)]
    if marker.exists():
        marker.unlink()
    rc = sim_tool.main(argv)
    if rc != 0:
        raise SystemExit(f"simulation failed with exit code {rc}")
    atomic.write_text(marker, json.dumps(settings, indent=2) + "\n")
    return True


def load_row_mesh(row_dir: Path) -> trimesh.Trimesh:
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
    sets = overrides(args) + sets + ["refine.enabled=" + ("true" if refine else "false")]
    argv = [str(sim_dir), "--poses", "gt", "--out", str(row_dir), "--params", str(args.params)]
    if args.steps is not None:
        argv += ["--steps", str(args.steps)]
    for item in sets:
        argv += ["--set", item]
    if not refine:
        argv.append("--no-refine")
    # rows running at once share the cores: map would take them all for each row (torch threads
    # and a front-end process), and oversubscribed, 2 rows on 2 cores ran 4x slower
    share = max(1, available_cores() // max(1, args.jobs))
    argv += ["--threads", str(share)] + (["--one-process"] if share == 1 else [])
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


def previous_rows(out: Path, names: list[str], simulated: bool, settings: dict) -> dict[str, dict]:
    """The rows ``names`` of the previous run's quality.json in ``out`` (for ``--reuse``); refused
    when that run used other ``settings`` (the keys of :func:`run_settings`; for a baseline, those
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
        keys = BASELINE_SETTINGS.get(name, [k for k in now if not k.startswith("poisson.")])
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


def run_settings(args, cfg) -> dict:
    """What a learned or baseline row depends on besides the simulation (quality.json keys),
    including every resolved setting, so that an edited params file or a changed default in the
    code refuses ``--reuse`` of a learned row (as JSON values, which is how the previous run's are
    read back)."""
    return {"steps_per_scan": args.steps, "params": str(args.params), "cpu_small": args.cpu_small,
            "sets": list(args.set),
            "mesher_resolution_m": cfg.mesher.resolution,
            "config": resolved(cfg), "poisson": dataclasses.asdict(POISSON)}


def resolved(cfg) -> dict:
    """Every setting of ``cfg`` as the JSON values a run's quality.json holds them in."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))
