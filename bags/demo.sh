#!/usr/bin/env bash
# make demo: simulate a street once, replay its bag into the mapper node in real time (10 Hz), let
# training finish, save, then score the mesh on the ground truth the scans observed and render it.
# Usage: bags/demo.sh DEMO_DIR OUT_DIR   (run inside the built environment; see the Makefile)
set -euo pipefail
demo=${1:-bags/demo_street}
out=${2:-out/demo}
: "${ROS_AUTOMATIC_DISCOVERY_RANGE:?run through make demo (DDS must stay on this host)}"
lib=install/hessianforge_ros/lib/hessianforge_ros

if [ ! -d "$demo/bag" ]; then
  echo "== simulating the demo street (first run only)"
  rm -rf "$demo"
  # poles, trees and parked cars every few metres: along a street of walls and ground alone,
  # KISS-ICP drifts 0.6 m in 40 m (the motion along it is barely observable)
  "$lib/simulate" --frames 50 --seed 7 --noise 0.02 --beams 64 --columns 1024 --distortion \
    --street "pole_spacing=[4.0, 8.0]" --street "tree_spacing=[4.0, 8.0]" \
    --street "car_gap=[0.5, 3.0]" --street "building_length=[4.0, 8.0]" --out "$demo" --bag
fi

mkdir -p "$out"
rm -f "$out/mesh.ply" "$out/poses.txt" "$out/map.pt"
echo "== starting the mapper node (its settings for this device, params/demo.yaml on top; log: $out/mapper.log)"
# shutdown_save mesh: the demo scores the mesh, so the node writes it however long it takes (by
# default it saves map.pt instead when meshing would outlast node.shutdown_timeout)
"$lib/mapper" --ros-args --params-file params/demo.yaml -p node.output_dir:="$out" \
  -p node.shutdown_save:=mesh >"$out/mapper.log" 2>&1 &
node=$!
trap 'kill -INT $node 2>/dev/null || true' EXIT

echo "== replaying $demo/bag into it at the recorded rate (10 scans a second)"
"$lib/replay" "$demo/bag" --topics /points --rate 1.0 --wait-for-subscribers --wait-timeout 120
echo "== the drive is over: training runs its steps for every scan, then settles the map with its final steps (at most 5 min)"
python - "$out/mapper.log" <<'PY'
import re, sys, time
log, last, still, deadline = sys.argv[1], None, 0, time.monotonic() + 300
pattern = re.compile(r"\| training [\d.]+ steps/s, (\d+) steps")
while time.monotonic() < deadline and still < 3:
    time.sleep(2)
    found = pattern.findall(open(log, errors="replace").read())
    steps = int(found[-1]) if found else None
    still = still + 1 if steps is not None and steps == last else 0
    last = steps
print(f"   training rests after {last} steps")
PY
echo "== stopping the node: it runs its final steps and saves the mesh and poses"
kill -INT $node
wait $node
trap - EXIT
grep -E "status|final steps: [0-9]+/[0-9]+ in|wrote" "$out/mapper.log" | tail -n 4

echo "== scoring on the ground truth the scans observed (within 0.5 m of a hit), in the odometry frame"
python - "$demo" "$out" <<'PY'
import sys
import numpy as np
import trimesh
from hessianforge_ros import metrics
from hessianforge_ros.datasets.kitti import KittiSequence
from hessianforge_ros.trajectory import pose_at
from hessianforge_ros.render import render_mesh_png
demo, out = sys.argv[1:]
seq = KittiSequence(demo)
hits = np.concatenate([f.points[::4] @ f.pose[:3, :3].T + f.pose[:3, 3] for f in (seq[i] for i in range(len(seq)))])
observed = metrics.observed_part(metrics.load_mesh(f"{demo}/gt_mesh.ply"), hits)
# odometry starts at identity at the first scan's deskew time (the end of its sweep)
first = pose_at(seq.stamps, seq.poses, seq.stamps[0] + float(seq[0].times.max()))
observed = (observed - first[:3, 3]) @ first[:3, :3]
trimesh.PointCloud(observed).export(f"{out}/gt_observed.ply")
mesh = metrics.load_mesh(f"{out}/mesh.ply")
render_mesh_png(mesh, f"{out}/mesh_shaded.png", title="make demo: the node's mesh after a 5 s drive at 10 Hz")
PY
"$lib/evaluate" "$out/mesh.ply" "$out/gt_observed.ply" --threshold 0.1 --samples 3000000 \
  --plot "$out/mesh_error.png" | tee "$out/metrics.json"
echo "== demo done: $out/mesh.ply, $out/mesh_shaded.png, $out/mesh_error.png, $out/metrics.json, $out/poses.txt"
