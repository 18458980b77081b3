"""The ROS-free logic of the live graph's nodes: each node in ``rthcp_ros`` wires topics to an
object here, so everything a node decides is reachable from a plain-Python test."""
