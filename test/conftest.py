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
# The shared helpers (ros_harness, test_fem_helpers, test_cbc_helpers) live here, beside the test folders
# that mirror the package's layout (fem/, linalg/, scene/, cbc/, ros/, experiments/).
TEST_DIR = str(Path(__file__).resolve().parent)
if TEST_DIR not in sys.path:
    sys.path.insert(0, TEST_DIR)

# Dense fits on a few hundred DOFs gain nothing from BLAS threads, and on 2 shared cores (ROS nodes of
# other tests, CI) spinning OpenBLAS threads made one 700 x 700 Cholesky take 1-2 s instead of 15 ms.
# Set before numpy is first imported (test modules import it after this file).
for _var in ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS'):
    os.environ.setdefault(_var, '1')

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', os.environ.get('CBC_ROS_DOMAIN_ID', str(os.getpid() % 100 + 1)))
