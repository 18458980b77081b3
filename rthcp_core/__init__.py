"""rthcp_core: RT-HCP (real-time hybrid control with a physics-informed model), ROS-free."""

__version__ = "0.1.0"
