# Offline mapping on a CPU (`map`, `make bench-quality`): the demo's narrower MLPs, every ray of a
# scan sampled for training (coverage: the mesher keeps only leaves that got samples) and more
# optimiser steps per scan than a live node can afford.
/**:
  ros__parameters:
    decoder:
      hidden_dim: 64
      latent_dim: 16
    sampling:
      rays_per_scan: 131072
      max_range: 40.0
    loss:
      hessian_samples: 64
    trainer:
      steps_per_scan: 40
      batch_size: 2048
      torch_threads: 1
    mesher:
      resolution: 0.1
