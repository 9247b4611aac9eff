# MaiCity (simulated 64-beam urban scans with an exact ground-truth mesh; F-score at 10 cm).
/**:
  ros__parameters:
    octree:
      leaf_size: 0.2
    sampling:
      min_range: 1.5
      max_range: 50.0
      surface_sigma: 0.08
    odometry:
      max_range: 80.0
    mesher:
      resolution: 0.1
