"""FLAME command line: bootstrap helpers, ros2-run resolution, demo and benchmarks."""
