#!/usr/bin/env bash
# make demo: simulate a street once, replay its bag into the mapper node, save and score the mesh.
# Usage: bags/demo.sh DEMO_DIR OUT_DIR   (run inside the built environment; see the Makefile)
set -euo pipefail
demo=${1:-bags/demo}
out=${2:-out/demo}
: "${ROS_AUTOMATIC_DISCOVERY_RANGE:?run through make demo (DDS must stay on this host)}"
lib=install/hessianforge_ros/lib/hessianforge_ros

if [ ! -d "$demo/bag" ]; then
  echo "== simulating the demo street (first run only)"
  rm -rf "$demo"
  "$lib/simulate" --frames 50 --seed 7 --noise 0.02 --beams 64 --columns 1024 --distortion --out "$demo" --bag
fi

mkdir -p "$out"
rm -f "$out/mesh.ply" "$out/poses.txt"
echo "== starting the mapper node (log: $out/mapper.log)"
"$lib/mapper" --ros-args --params-file params/demo.yaml -p node.output_dir:="$out" >"$out/mapper.log" 2>&1 &
node=$!
trap 'kill -INT $node 2>/dev/null || true' EXIT

echo "== replaying $demo/bag into it"
"$lib/replay" "$demo/bag" --topics /points --rate 0.1 --wait-for-subscribers --wait-timeout 60
sleep 5  # let training take the last queued scans
echo "== stopping the node: it saves the mesh and poses on shutdown"
kill -INT $node
wait $node
trap - EXIT
tail -n 5 "$out/mapper.log"

echo "== scoring the mesh against the exact ground truth near the path, in the odometry frame"
python - "$demo" "$out" <<'PY'
import sys, numpy as np, trimesh
from hessianforge_ros.datasets.kitti import KittiSequence
from hessianforge_ros.datasets.lidar import pose_at
demo, out = sys.argv[1:]
seq = KittiSequence(demo)
# odometry starts at identity at the first scan's deskew time (the end of its sweep)
t0 = seq.stamps[0] + float(seq[0].times.max())
first = pose_at(seq.stamps, seq.poses, t0)
gt = trimesh.load(f"{demo}/gt_mesh.ply")
# score the part of the street the sensor saw well: ground truth within 20 m of the driven path
path = seq.poses[:, :2, 3]
near = np.min(np.linalg.norm(gt.triangles_center[:, None, :2] - path[None], axis=2), axis=1) < 20.0
gt.update_faces(near)
gt.remove_unreferenced_vertices()
gt.apply_transform(np.linalg.inv(first))
gt.export(f"{out}/gt_in_odometry_frame.ply")
PY
"$lib/evaluate" "$out/mesh.ply" "$out/gt_in_odometry_frame.ply" --threshold 0.1 --plot "$out/mesh_error.png" | tee "$out/metrics.json"
echo "== demo done: $out/mesh.ply, $out/poses.txt, $out/mesh_error.png, $out/metrics.json"
