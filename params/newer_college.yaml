# Newer College (Ouster OS1-64 handheld, 10 Hz, college quad; F-score at 20 cm).
/**:
  ros__parameters:
    octree:
      leaf_size: 0.3
    sampling:
      min_range: 1.5        # m, the operator walking with the sensor
      max_range: 50.0
      surface_sigma: 0.1
    odometry:
      max_range: 50.0
      min_range: 1.5
      deskew: true          # Ouster clouds carry a per-point `t` (ns)
    mesher:
      resolution: 0.15
    node:
      input_topic: points
      sensor_frame: os_sensor
