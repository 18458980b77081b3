from glob import glob

from setuptools import find_packages, setup

package_name = "rthcp_ros"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(include=["rthcp_core", "rthcp_core.*", "rthcp_ros", "rthcp_ros.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob("config/*.yaml")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="rthcp developers",
    maintainer_email="rthcp@example.org",
    description="RT-HCP on a Furuta pendulum: ROS 2 nodes and a ROS-free core.",
    license="Apache-2.0",
    tests_require=["pytest"],
    entry_points={
        "console_scripts": [
            "rthcp = rthcp_core.headless.cli:main",
            "bridge = rthcp_ros.bridge_node:main",
            "planner = rthcp_ros.planner_node:main",
            "executor = rthcp_ros.executor_node:main",
            "learner = rthcp_ros.learner_node:main",
            "recorder = rthcp_ros.recorder_node:main",
        ],
    },
)
