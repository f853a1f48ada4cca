"""ament_python build of the delta_tdcfos ROS 2 package (colcon build / ros2 run)."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "delta_tdcfos"

CONSOLE_SCRIPTS = [
    "delta_simulator = delta_common.node_main:delta_simulator",
    "delta_trajectory = delta_common.node_main:delta_trajectory",
    "delta_controller = delta_common.node_main:delta_controller",
    "delta_recorder = delta_common.node_main:delta_recorder",
    "delta_analyze = delta_bag.analyze:main",
    "delta_replay = delta_bag.replay:main",
    "delta_can_bridge = delta_common.node_main:delta_can_bridge",
    "delta_virtual_drives = delta_can.virtual_drives:main",
    "delta_visualizer = delta_common.node_main:delta_visualizer",
    "delta_compose = delta_common.compose:main",
    "delta_experiment = delta_experiment.cli:main",
    "delta_bench = delta_bench.suite:main",
    "delta_study = delta_experiment.study:main",
]

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml", "README.md"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml") + glob("config/*.xml")),
        (f"share/{PACKAGE}/config/can", glob("config/can/*.eds")),
        (f"share/{PACKAGE}/config/foxglove", glob("config/foxglove/*.json")),
        (f"share/{PACKAGE}/config/rviz", glob("config/rviz/*.rviz")),
    ],
    package_data={"": ["*.eds"]},
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="delta_tdcfos maintainers",
    maintainer_email="maintainers@delta-tdcfos.invalid",
    description="TDCFOS control of a parallel Delta robot over a ROS 2 node graph",
    license="Apache-2.0",
    tests_require=["pytest"],
    entry_points={"console_scripts": CONSOLE_SCRIPTS},
)
