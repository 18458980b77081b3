"""rthcp_ros: thin ROS 2 nodes over rthcp_core (bridge, planner, executor, learner, recorder)."""
