"""The topics of the rthcp graph and their message types: the one place both are named.

The ROS nodes (``rthcp_ros.common``, the recorder), the bag code that reads what they
recorded, and the recorder's default topic list all take them from here.
"""
from __future__ import annotations

JOINT_STATES = "/furuta/joint_states"
COMMAND = "/furuta/command"
PLAN = "/rthcp/plan"
EPISODE = "/rthcp/episode"
CHECKPOINT = "/rthcp/checkpoint"
DIAGNOSTICS = "/diagnostics"

JOINT_STATE_TYPE = "sensor_msgs/msg/JointState"
COMMAND_TYPE = "std_msgs/msg/Float64MultiArray"
PLAN_TYPE = "trajectory_msgs/msg/JointTrajectory"
EPISODE_TYPE = "std_msgs/msg/String"          # an rthcp_core.messages.EpisodeEvent as JSON
CHECKPOINT_TYPE = "std_msgs/msg/String"       # JSON {path, version, step}
DIAGNOSTICS_TYPE = "diagnostic_msgs/msg/DiagnosticArray"

#: topic -> message type of every topic the graph publishes (the recorder records these)
MESSAGE_TYPES = {JOINT_STATES: JOINT_STATE_TYPE, COMMAND: COMMAND_TYPE, PLAN: PLAN_TYPE,
                 EPISODE: EPISODE_TYPE, CHECKPOINT: CHECKPOINT_TYPE,
                 DIAGNOSTICS: DIAGNOSTICS_TYPE}
