"""Shared pytest set-up for the cbc_ros tests.

Keeps the source tree importable however pytest is started, and gives any ROS node started by a test
a loopback-only DDS in a domain of its own, also when the tests are run outside
``scripts/with_env.sh`` (which sets the same variables).
"""

import os
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]

if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', os.environ.get('CBC_ROS_DOMAIN_ID', str(os.getpid() % 100 + 1)))
