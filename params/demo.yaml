# The `make demo` street on a 2-core CPU: the paper's method with narrower MLPs and smaller batches.
/**:
  ros__parameters:
    decoder:
      hidden_dim: 64
      latent_dim: 16
    sampling:
      rays_per_scan: 8000
      max_range: 40.0
    loss:
      hessian_samples: 64
    trainer:
      steps_per_scan: 8
      batch_size: 2048
      torch_threads: 1
      # on shutdown, before the save: these settings on the first 30 scans of the quality street,
      # 400 steps: C-L1 0.0438 -> 0.0375 m, F 86.9 -> 88.8 %, about a minute on one core
      final_steps: 400
    mesher:
      resolution: 0.1
      local_radius: 20.0
    node:
      input_topic: points
      queue_size: 4
      mesh_period: 3.0
      output_dir: out/demo
