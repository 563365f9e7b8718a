"""FLAME aggregator node: client registry, Flower strategies over a ROS 2 grid, per-round checkpoints."""
