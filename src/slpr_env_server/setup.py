"""ament_python package that is also pip-installable (the algorithms import without ROS sourced)."""
from setuptools import find_packages, setup

PACKAGE = "slpr_env_server"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    package_data={PACKAGE: ["fastdds_discovery.xml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="SLPR developers",
    maintainer_email="slpr@example.org",
    description="SLPR engine environment and env_server node",
    license="Apache-2.0",
    entry_points={"console_scripts": [f"env_server = {PACKAGE}.node:main"]},
)
