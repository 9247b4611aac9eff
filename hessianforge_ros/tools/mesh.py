"""``mesh``: the whole mesh of a saved map (``map.pt``, from the node's ``~/save_map`` or its
shutdown when meshing would not fit ``node.shutdown_timeout``).

Writes the refined mesh at the map's full resolution, the same as ``~/save_mesh`` would have.
Exit codes: 0 success, 1 the mesh could not be written, 2 bad arguments or a file that is no map
(the message names it).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tqdm import tqdm

from ..config import describe
from ..params_file import parse_assignments


def parse_args(argv):
    p = argparse.ArgumentParser(
        prog="mesh", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Mesh a saved map (map.pt) at full resolution, refined, as ~/save_mesh does.",
        epilog="The map's own settings are used; mesher.* and refine.* ones may be changed "
               "with --set.\nParameters:\n" + describe())
    p.add_argument("map", type=Path, help="a map file written by the node or by save_checkpoint")
    p.add_argument("--out", type=Path, required=True, help="mesh file to write (.ply, .obj, ...)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a parameter, e.g. --set mesher.resolution=0.05")
    p.add_argument("--no-refine", action="store_true", help="skip the test-time refinement")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    from ..mapper import EmptyMesh, Mapper

    try:
        mapper = Mapper.from_checkpoint(args.map, use_odometry=False)
        mapper.set_output(parse_assignments(args.set))
    except (OSError, ValueError) as exc:  # ConfigError is a ValueError
        print(f"mesh: {exc}", file=sys.stderr)
        return 2
    bar = tqdm(desc="mesh", unit="block")

    def progress(done, total):
        bar.total = total
        bar.update(done - bar.n)

    try:
        mesh = mapper.save_mesh(args.out, refine=not args.no_refine, live=True, progress=progress)
    except OSError as exc:
        print(f"mesh: {args.out}: {exc}", file=sys.stderr)
        return 1
    except EmptyMesh as exc:
        print(f"mesh: {exc}", file=sys.stderr)
        return 1
    finally:
        bar.close()
    print(f"mesh: {len(mesh.vertices)} vertices, {len(mesh.faces)} faces -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
