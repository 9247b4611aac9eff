"""Reconstruction quality of a predicted mesh against a ground truth (GT) mesh or point cloud.

Protocol (the one SHINE-Mapping and PIN-SLAM report their mapping results with):

1. The predicted mesh is sampled uniformly by area; a GT mesh is sampled the same way, a GT point
   cloud is used as it is.
2. The prediction is cropped to the GT's axis-aligned bounding box, padded by ``crop_padding``:
   what lies outside cannot be checked against the GT.
3. Both point sets are voxel down-sampled (one mean point per 2 cm voxel), which makes the result
   independent of how densely either side was sampled or scanned.
4. Nearest-neighbour distances are taken both ways. Accuracy is the mean prediction-to-GT distance
   over the prediction points closer than ``truncation_acc`` to the GT; farther points are dropped
   from accuracy and from precision. Completeness is the mean GT-to-prediction distance with every
   distance clamped at ``truncation_com``, so a hole costs at most that much per GT point.
5. Chamfer-L1 is (accuracy + completeness) / 2; Chamfer-L2 is the root of the mean of the two mean
   squared distances, over the same truncated and clamped distances. Precision and recall are the
   percentages of the retained prediction points and of the GT points whose distance is below the
   F-score threshold (0.1 m; the published Newer College tables use 0.2 m); the F-score is their
   harmonic mean.

Two steps differ in detail from the published scripts, without changing the numbers they give on
large scenes: the crop keeps the sampled points inside the box (rather than whole triangles), and
the padding applies to all three axes (rather than only to z).

Comparing several methods on one region: :func:`common_region` keeps the coarse voxels that every
prediction occupies (sampled by :func:`coverage_samples`), and passing it as ``region`` crops the GT
and each prediction to it.

Ground truth inside the scene's solids (the ground under a car, shared walls), which no ray
reaches: :func:`inside_solids` finds it, so that a score can leave it out.

Smoothness: :func:`mean_abs_curvature` averages the absolute discrete mean curvature of the
predicted mesh over the vertices selected by :func:`flat_region_mask`, i.e. where the GT is planar.

Lengths are metres unless a name says otherwise (``_cm``); point arrays are float ``(N, 3)``.
"""
from __future__ import annotations

from .reference import Reference, EvalInputError, load_mesh, load_reference, sample_mesh, sample_surface
from .hidden import inside_solids
from .region import voxel_down_sample, crop_to_bounds, VoxelRegion, coverage_samples, common_region, observed_part
from .protocol import EvalConfig, Metrics, prepare_points, nearest_distances, metrics_from_distances, evaluate_points, evaluate_mesh
from .smoothness import vertex_mean_curvature, mean_abs_curvature, flat_region_mask
from .figures import render_error_png, render_meshes_side_by_side

__all__ = ['Reference', 'EvalInputError', 'EvalConfig', 'Metrics', 'load_mesh', 'load_reference', 'sample_mesh', 'sample_surface', 'inside_solids', 'voxel_down_sample', 'crop_to_bounds', 'VoxelRegion', 'coverage_samples', 'common_region', 'prepare_points', 'nearest_distances', 'metrics_from_distances', 'evaluate_points', 'evaluate_mesh', 'observed_part', 'vertex_mean_curvature', 'mean_abs_curvature', 'flat_region_mask', 'render_error_png', 'render_meshes_side_by_side']
