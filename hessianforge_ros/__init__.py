"""hessianforge_ros: online LiDAR mapping with a Hessian-regularised neural signed distance field.

The engine (octree, decoder, sampling, losses, training, meshing, refinement, metrics, datasets) is
ROS-free; ``node`` and ``tools`` sit on top of it.
"""
__version__ = "0.1.0"
