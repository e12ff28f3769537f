"""ament_python package definition: builds with colcon in a ROS install and with pip in a venv."""
from setuptools import find_packages, setup

PACKAGE = "cyberloc_ros"

# One console script per node; the orchestrator and users start nodes by these names.
NODE_ENTRY_POINTS = [
    "cyberloc_replay = cyberloc_ros.nodes.replay:main",
    "cyberloc_retrieval = cyberloc_ros.nodes.retrieval:main",
    "cyberloc_matcher = cyberloc_ros.nodes.matcher:main",
    "cyberloc_pnp = cyberloc_ros.nodes.pnp:main",
    "cyberloc_consensus = cyberloc_ros.nodes.consensus:main",
    "cyberloc_refiner = cyberloc_ros.nodes.refiner:main",
    # not a node of the graph: a hostile publisher on its topics, for robustness tests of a deployment
    "cyberloc_rogue = cyberloc_ros.nodes.rogue:main",
]

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=["cyberloc_ros", "cyberloc_ros.*", "msg_bridges", "msg_bridges.*"]),
    package_data={PACKAGE: ["config/*.xml", "config/*.yaml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="CyberLoc-ROS maintainers",
    maintainer_email="maintainers@cyberloc-ros.invalid",
    description="Long-term multi-session visual localization (CyberLoc) as a ROS 2 node graph.",
    license="Apache-2.0",
    python_requires=">=3.10",
    entry_points={"console_scripts": ["cyberloc = cyberloc_ros.cli:main", *NODE_ENTRY_POINTS]},
)
