"""Build script for the ament_python package cbc_ros (used by colcon)."""

import os
from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'cbc_ros'
NODES = ('compliance_estimator', 'deformation_server', 'phantom_scanner')

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/config', sorted(glob('config/*.yaml'))),
        ('share/' + PACKAGE + '/launch', sorted(glob('launch/*.launch.py'))),
        ('share/' + PACKAGE + '/meshes', [p for p in sorted(glob('meshes/*')) if os.path.isfile(p)]),
    ],
    install_requires=['setuptools'],
    extras_require={'amg': ['pyamg']},   # optional: AMG preconditioner for large full models
    zip_safe=True,
    maintainer='cbc_ros developers',
    maintainer_email='cbc-ros-dev@example.com',
    description='Compliance boundary conditions for ROI soft-tissue FEM, with ROS 2 Jazzy nodes.',
    license='Apache-2.0',
    # Scripts, not console_scripts: a console script runs site and importlib.metadata (about 100 ms)
    # before the package's first line, and a SIGINT meanwhile ended it with a traceback
    # (cbc_ros/ros/runtime/startup.py).  Each bin/<node> calls cbc_ros.ros.nodes.<node>:main.
    scripts=['bin/' + node for node in NODES],
)
