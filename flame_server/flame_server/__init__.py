"""FLAME aggregator node hosting a Flower ServerApp over a ROS 2 grid; the FLAME protocol as its default ServerApp."""
