"""ament_python packaging: `colcon build` installs the executables in lib/hessianforge_ros/."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "hessianforge_ros"
EXECUTABLES = {
    "mapper": "hessianforge_ros.tools.mapper:main",
    "simulate": "hessianforge_ros.tools.simulate:main",
    "convert": "hessianforge_ros.tools.convert:main",
    "replay": "hessianforge_ros.tools.replay:main",
    "map": "hessianforge_ros.tools.map:main",
    "evaluate": "hessianforge_ros.tools.evaluate:main",
    "mesh": "hessianforge_ros.tools.mesh:main",
}

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=[PACKAGE, f"{PACKAGE}.*", "msg_adapters", "msg_adapters.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/params", sorted(glob("params/*"))),
        (f"share/{PACKAGE}/launch", sorted(glob("launch/*.launch.py"))),
        (f"share/{PACKAGE}/rviz", sorted(glob("rviz/*.rviz"))),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="hessianforge_ros maintainers",
    maintainer_email="maintainers@hessianforge.dev",
    description="Online LiDAR mapping with a neural SDF and Hessian-regularised smooth meshes.",
    license="BSD-3-Clause",
    entry_points={"console_scripts": [f"{name} = {target}" for name, target in EXECUTABLES.items()]},
)
