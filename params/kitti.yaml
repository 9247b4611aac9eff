# KITTI odometry (Velodyne HDL-64E, 10 Hz, urban driving; ground-truth mesh: none).
/**:
  ros__parameters:
    octree:
      leaf_size: 0.3
    sampling:
      min_range: 2.5        # m, the car's own roof returns
      max_range: 50.0
      surface_sigma: 0.1
    odometry:
      max_range: 100.0
      min_range: 2.5
    trainer:
      steps_per_scan: 20
      batch_size: 8192
    mesher:
      resolution: 0.15
      local_radius: 30.0
    node:
      input_topic: points
      map_frame: map
      sensor_frame: velodyne
