# Default settings for the mapper node and the offline tools (ROS 2 parameter-file format).
# Every key, its meaning and its allowed range: `ros2 run hessianforge_ros mapper --help`.
/**:
  ros__parameters:
    octree:
      leaf_size: 0.2        # m, finest feature node
      levels: 3
      feature_dim: 8
    decoder:
      kind: vcycle          # vcycle (the paper) | plain (ablation)
      hidden_dim: 128
      hidden_layers: 2
    loss:
      hessian_mode: hybrid  # off | hybrid | autograd
      hessian_weight: 1.0e-6
    trainer:
      steps_per_scan: 20
      batch_size: 8192
      torch_threads: 1      # 1 leaves a core for odometry and DDS on a 2-core machine
    mesher:
      resolution: 0.1       # m
    refine:
      enabled: true
      iterations: 3
    node:
      input_topic: points
      map_frame: map
      mesh_period: 2.0
      output_dir: out
