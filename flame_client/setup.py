from setuptools import find_packages, setup

PACKAGE = "flame_client"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="FLAME-ROS maintainers",
    maintainer_email="maintainers@flame-ros.dev",
    description="FLAME robot-client node hosting a Flower ClientApp, the demo recorder, and the BC and toy ClientApps.",
    license="Apache-2.0",
    entry_points={"console_scripts": [
        "robot_client = flame_client.executables:robot_client",
        "fleet = flame_client.executables:fleet",
        "demo_recorder = flame_client.executables:demo_recorder",
        "bag_player = flame_client.executables:bag_player",
        "policy_node = flame_client.executables:policy_node",
    ]},
)
