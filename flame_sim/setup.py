from setuptools import find_packages, setup

PACKAGE = "flame_sim"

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
    description="FLAME simulated robot: MuJoCo Franka Panda, the four FLAME tasks, variation factors and the sim node.",
    license="Apache-2.0",
    entry_points={"console_scripts": ["sim_node = flame_sim.executables:sim_node"]},
)
