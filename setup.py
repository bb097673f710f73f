"""Build script: ament_python layout so that `ros2 run openpano_ros <exe>` works after colcon build."""
import re
from glob import glob
from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = 'openpano_ros'
# the one source of the version is package.xml (what rosdep, colcon and bloom read)
VERSION = re.search(r'<version>([^<]+)</version>', (Path(__file__).parent / 'package.xml').read_text()).group(1)

setup(
    name=PACKAGE,
    version=VERSION,
    packages=find_packages(exclude=['test', 'test.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', [f'resource/{PACKAGE}']),
        (f'share/{PACKAGE}', ['package.xml']),
        (f'share/{PACKAGE}/config', glob('config/*')),
        (f'share/{PACKAGE}/calib', glob('calib/*')),
        (f'share/{PACKAGE}/launch', glob('launch/*.launch.py')),
    ],
    package_data={PACKAGE: ['data/*']},
    python_requires='>=3.10',
    install_requires=['numpy>=1.24', 'opencv-python-headless>=4.8,<5', 'PyYAML>=6', 'pymavlink>=2.4', 'rosbags>=0.10',
                      'numba>=0.59', 'av>=12'],  # av: PyAV (FFmpeg's libraries in its wheels), replay --video
    extras_require={
        'ros': ['ros-jazzy-rclpy', 'ros-jazzy-common-interfaces', 'ros-jazzy-rmw-fastrtps-cpp'],
        'test': ['pytest>=7', 'colcon-core', 'colcon-ros', 'colcon-python-setup-py', 'colcon-recursive-crawl',
                 'catkin_pkg', 'scikit-image', 'mcap', 'ruff==0.17.7',
                 'pyright[nodejs]==1.1.414'],  # type checker (.ci/run); nodejs: Node from a wheel, no npm
        'cluster': ['ray>=2.9'],  # replay --engine ray: a folder of bags on a Ray cluster
    },
    zip_safe=True,
    maintainer='openpano_ros developers',
    maintainer_email='openpano@example.com',
    description='Calibrated four-fisheye ERP panoramas, raw views and navigation association for ROS 2.',
    license='MIT',
    entry_points={
        'console_scripts': [
            'openpano = openpano_ros.cli.main:main',
            'camera_group = openpano_ros.ros.nodes.camera_group:main',
            'stitcher = openpano_ros.ros.nodes.stitcher:main',
            'nav_bridge = openpano_ros.ros.nodes.nav_bridge:main',
            'replay = openpano_ros.cli.main:replay_main',
        ],
    },
)
