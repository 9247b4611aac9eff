"""What the ``mapper`` node writes and how it closes: the save services (mesh.ply, map.pt,
poses.txt) and the shutdown (the scans in flight, the final steps, the save, within
``node.shutdown_timeout``). A part of :class:`hessianforge_ros.node.MapperNode`, apart because it is
a concept of its own; it uses the node's mapper, front end, workers, settings and logger.
"""
from __future__ import annotations

import time
from pathlib import Path

import torch

from .mapper import EmptyMesh
from .runtime import available_cores
from .workers import Throttle

SAVE_MARGIN = 1.3  # the save's estimate (its meshing) widened for the refinement and the writing
CHECKPOINT_BYTES_PER_S = 100e6  # a map file's writing pace assumed at shutdown (regions on disk are copied too)


class NothingMapped(RuntimeError):
    """A save was asked for before any scan was ingested."""


class MapFiles:
    """The files and the closing of MapperNode (a mixin: it holds no state of its own)."""

    # ------------------------------------------------------------------ files
    def mapped(self) -> bool:
        return self.ingested > 0 or self.restored

    def save_mesh(self, live: bool = False) -> Path:
        """mesh.ply of the whole map; ``live``: of the field itself (training has stopped)."""
        if not self.mapped():
            raise NothingMapped("nothing mapped yet (no scan has been ingested)")
        path = self.output_dir / "mesh.ply"
        with self._save_lock:
            mesh = self.mapper.save_mesh(path, live=live)
        self.get_logger().info(f"wrote {path} ({len(mesh.vertices)} vertices, {len(mesh.faces)} faces)")
        return path

    def save_poses(self) -> Path:
        path = self.output_dir / "poses.txt"
        with self._save_lock:
            self.mapper.save_poses(path)
        self.get_logger().info(f"wrote {path} ({len(self.mapper.poses)} poses)")
        return path

    def save_map(self) -> tuple[Path, Path]:
        return self._save_checkpoint(), self.save_poses()

    def _save_checkpoint(self) -> Path:
        if not self.mapped():
            raise NothingMapped("nothing mapped yet (no scan has been ingested)")
        path = self.output_dir / "map.pt"
        with self._save_lock:
            self.mapper.save_checkpoint(path)
        self.get_logger().info(f"wrote {path}")
        return path

    def _answer(self, response, action):
        try:
            response.message = action()
            response.success = True
        except (NothingMapped, EmptyMesh) as exc:  # too early: an answer, not a fault
            response.success, response.message = False, str(exc)
        except Exception as exc:
            response.success = False
            response.message = f"{type(exc).__name__}: {exc}"
            self.get_logger().error(f"save failed: {response.message}")
        return response

    def _on_save_mesh(self, request, response):
        return self._answer(response, lambda: str(self.save_mesh()))

    def _on_save_map(self, request, response):
        def action():
            checkpoint, poses = self.save_map()
            return f"{checkpoint} (poses: {poses})"
        return self._answer(response, action)

    # ------------------------------------------------------------------ shutdown
    def final_steps(self, deadline: float, save_s: float = 0.0) -> None:
        """The ``trainer.final_steps`` replay-only steps, learning rate decayed
        (``Trainer.consolidate``), that the training thread did not take while no scan came
        since the last one, until ``deadline`` (time.monotonic()); ``save_s``: the time the save
        after them is expected to take (s, logged). A signal (KeyboardInterrupt) or an error ends
        them early; the field as it is then gets saved."""
        steps = self.cfg.trainer.final_steps
        if steps <= 0 or self.ingested == 0:
            return
        log, started = self.get_logger(), time.monotonic()
        done = min(self.training.final_done, steps)  # the training thread has stopped
        if done >= steps:
            log.info(f"final steps: all {steps} ran while no scan came, since the last one: saving")
            return
        log.info(f"final steps: {steps - done} over the whole map before saving"
                 + (f" ({done} of {steps} ran while no scan came)" if done else "")
                 + f", for at most {max(0.0, deadline - started):.0f} s (a second signal skips the "
                 f"rest; the save takes about {save_s:.0f} s)")
        progress = Throttle(self.cfg.node.status_period)
        progress.admit("final steps")  # the line above is the first of the period
        start = done

        def logged(steps_range):
            nonlocal done
            for i in steps_range:
                if progress.admit("final steps")[0]:
                    log.info(f"final steps: {done}/{steps}")
                yield i
                done = i + 1  # consolidate has taken step i when it asks for the next

        try:
            self._in_final_steps = True  # a second stop signal ends them (KeyboardInterrupt)
            losses = self.mapper.consolidate(progress=logged, deadline=deadline, start=start)
            log.info(f"final steps: {done}/{steps} in {time.monotonic() - started:.1f} s, "
                     f"loss {losses.get('total', float('nan')):.4f}")
        except KeyboardInterrupt:
            log.warning(f"final steps interrupted after {done}/{steps}: saving the field as it is")
        except Exception as exc:
            log.error(f"final steps failed after {done}/{steps} ({type(exc).__name__}: {exc}): "
                      "saving the field as it is")
        finally:
            self._in_final_steps = False

    def holds_signals(self) -> bool:
        """Whether a stop signal now is held back (counted, not raised): while closing, except
        during the final steps, which it cuts short."""
        return self._closing and not self._in_final_steps

    def close(self) -> int:
        """Stop taking scans, ingest those in flight, settle the field and save it within
        ``node.shutdown_timeout`` (the final steps end in time for the save, whose length is
        estimated by meshing a sample of the map; ``node.shutdown_save``: the map file instead of
        the mesh when the mesh would not fit; a save longer than the whole timeout still runs to
        its end; the map file too when the field has no surface yet). Returns the exit status (0, or 1
        when the final save failed)."""
        deadline = time.monotonic() + self.cfg.node.shutdown_timeout
        self._closing = True
        self.meshing.stop()  # waits for a meshing in progress
        for lock in (self._scan_lock, self._save_lock):
            with lock:  # wait for a callback still running
                pass
        if self.front.in_flight:
            self.get_logger().info(f"ingesting the {self.front.in_flight} scans in flight before exit")
        # the front end's share of the time: half of it at most
        while self.front.in_flight > 0 and self.front.alive and time.monotonic() < deadline - 0.5 * self.cfg.node.shutdown_timeout:
            time.sleep(0.02)
        # its state (hit map) kept for a map file saved at shutdown
        self.front.close(keep_state=self.cfg.node.save_on_shutdown and self.cfg.node.shutdown_save != "mesh")
        self.results.join(5.0)
        self.training.stop()
        self.log_status()
        if not self.cfg.node.save_on_shutdown:
            return 0
        if not self.mapped():
            self.get_logger().info("nothing mapped: no files written")
            return 0
        # training and the front end are done: the final steps and the save take every core
        torch.set_num_threads(available_cores())
        mesh_s = SAVE_MARGIN * self.mapper.mesh_seconds(live=True)
        map_bytes = sum(self.mapper.memory().values()) + self.mapper.regions()["disk_bytes"]
        map_s = SAVE_MARGIN * map_bytes / CHECKPOINT_BYTES_PER_S
        choice, left = self.cfg.node.shutdown_save, deadline - time.monotonic()
        as_map = choice == "map" or (choice == "auto" and mesh_s > left and map_s < mesh_s)
        if as_map:
            if choice == "auto":
                self.get_logger().warning(
                    f"the whole mesh would take about {mesh_s:.0f} s, beyond the {max(0.0, left):.0f} s "
                    f"left of node.shutdown_timeout: saving the map instead (about {map_s:.0f} s); "
                    f"mesh it with: mesh {self.output_dir / 'map.pt'} --out mesh.ply")
            self.final_steps(deadline - map_s, map_s)
            saves = (self._save_checkpoint, self.save_poses)
        else:
            self.final_steps(deadline - mesh_s, mesh_s)
            saves = (lambda: self.save_mesh(live=True), self.save_poses)  # training is over: no copy
        failed = 0
        for save in saves:  # each file on its own: one failing keeps the other
            try:
                save()
            except EmptyMesh as exc:  # too little training for a surface: keep what was learned
                self.get_logger().warning(f"final save: {exc}: saving the map instead "
                                          f"(continue it with node.map_file:={self.output_dir / 'map.pt'})")
                try:
                    self._save_checkpoint()  # poses.txt is the next save of the loop
                except Exception as exc:
                    failed += 1
                    self.get_logger().error(f"final save failed: {type(exc).__name__}: {exc}")
            except Exception as exc:
                failed += 1
                self.get_logger().error(f"final save failed: {type(exc).__name__}: {exc}")
        if self.signals_held:
            self.get_logger().warning(f"{self.signals_held} stop signal(s) held back while closing: "
                                      "the save came first")
        return 1 if failed else 0
