"""``ros2 launch cbc_ros demo.launch.py``: the demo's three nodes, as ``python -m cbc_ros.demo`` starts them.

``phantom_scanner`` on the full model (``config/<scene>.yaml``, the only node that reads the full mesh),
``compliance_estimator`` and ``deformation_server`` on the ROI model (``config/<scene>_roi.yaml``).
Arguments: ``scene`` (``pelvis``, default, or ``phantom3d``; the synthetic pelvis of the README),
``observe`` (``nodes``, ``surface`` or ``markers``) and ``snr`` (the scanner's measurement noise).  The
demo's own comparison (ground truth, the paper's estimator, the conventional baselines) stays in
``python -m cbc_ros.demo``; call ``phantom_scanner/scan`` to palpate, query ``force_query``.
Needs launch_ros (``ros-jazzy-launch-ros``); set ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` as the demo does.
"""
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

PACKAGE = 'cbc_ros'


def _config(*name):
    return PathJoinSubstitution([FindPackageShare(PACKAGE), 'config', list(name)])


def generate_launch_description():
    """The scanner on ``<scene>.yaml``, the estimator and the server on ``<scene>_roi.yaml``."""
    scene, observe = LaunchConfiguration('scene'), LaunchConfiguration('observe')
    roi = _config(scene, '_roi.yaml')
    return LaunchDescription([
        DeclareLaunchArgument('scene', default_value='pelvis', description='pelvis or phantom3d'),
        DeclareLaunchArgument('observe', default_value='nodes', description='nodes, surface or markers'),
        DeclareLaunchArgument('snr', default_value='20.0', description="the scanner's signal-to-noise ratio"),
        Node(package=PACKAGE, executable='phantom_scanner', name='phantom_scanner', output='screen',
             parameters=[_config(scene, '.yaml'), {'observe': observe, 'snr': LaunchConfiguration('snr')}]),
        Node(package=PACKAGE, executable='compliance_estimator', name='compliance_estimator', output='screen',
             parameters=[roi, {'observe': observe}]),
        Node(package=PACKAGE, executable='deformation_server', name='deformation_server', output='screen',
             parameters=[roi]),
    ])
