from setuptools import find_packages, setup

PACKAGE = "flame_learning"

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
    description="FLAME's learning side: policy, bags and dataset, training, metrics, rollouts, central evaluation.",
    license="Apache-2.0",
    entry_points={"console_scripts": []},
)
