from setuptools import find_packages, setup

PACKAGE = "flame_transport"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
        ("share/" + PACKAGE + "/config", ["config/fastdds.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="FLAME-ROS maintainers",
    maintainer_email="maintainers@flame-ros.dev",
    description="Flower Messages over ROS 2: conversion to and from flame_msgs, checksums, validation, QoS.",
    license="Apache-2.0",
    entry_points={"console_scripts": []},
)
