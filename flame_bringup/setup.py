from glob import glob

from setuptools import find_packages, setup

PACKAGE = "flame_bringup"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
        ("share/" + PACKAGE + "/config", sorted(glob("config/*.yaml"))),  # params files of every node
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="FLAME-ROS maintainers",
    maintainer_email="maintainers@flame-ros.dev",
    description="FLAME command line: bootstrap helpers, ros2-run resolution, demo and benchmarks.",
    license="Apache-2.0",
    entry_points={"console_scripts": []},
)
