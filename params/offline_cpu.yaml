# Offline mapping on a CPU (`map`, `make bench-quality`): the demo's narrower MLPs, every ray of a
# scan sampled for training (coverage: the mesher keeps only leaves that got samples), more free-space
# samples, more optimiser steps per scan than a live node can afford, final steps over the whole map
# once the scans are in, a mesh grid of half the leaf size, and a Hessian weight tuned on the street
# (README, quality figures).
/**:
  ros__parameters:
    node:
      # the paper's defaults beneath these settings, not the CPU profile's (`map` reads params as
      # the node does: node.profile auto would put the cpu profile beneath on this machine)
      profile: paper
    decoder:
      hidden_dim: 64
      latent_dim: 16
    sampling:
      rays_per_scan: 131072
      # ~5 % of free samples land in the octree (the rest are dropped): 32 per ray carve the free
      # side of edges that surface samples behind nearby hits inflate (30 scans: C-L1 -3 %)
      free_samples: 32
      # hits out to 80 m (the paper's 40 m before): on 60 scans recall on observed surface went
      # 47.0 -> 66.4 % on the square and 54.1 -> 75.4 % on the hills, precision within 0.5
      # points, mapping no slower (docs/coverage.md)
      max_range: 80.0
    loss:
      hessian_samples: 64
      # chosen on 30 scans of the benchmark street (README): 1e-6 is neutral, 1e-4 over-smooths
      # thin parts (recall -4 %), 1e-5 is smoother than both baselines at equal F
      hessian_weight: 1.0e-5
      # stencils may cross leaf faces, as in the paper: with the gradient bound (trainer) the
      # cross-cell term measured better than the in-cell one (30 scans: C-L1 0.0362 vs 0.0366, smoother)
      fd_within_cell: false
    trainer:
      steps_per_scan: 40
      batch_size: 2048
      torch_threads: 1
      # 400 final steps on 30 scans: C-L1 -6 %, flat ground 20 % smoother; 1000 for the 100-scan street
      final_steps: 1000
    mesher:
      # half the leaf edge: a grid cell is meshed only when its 8 corners lie in allocated, sampled
      # leaves, so at 0.1 m every cell straddling a leaf face at the map's border is lost (30 scans,
      # same field: 0.05 m gave recall 90.4 vs 84.9 %, C-L1 0.0296 vs 0.0336)
      resolution: 0.05
