"""The three nodes and their executables.

- :mod:`.estimator_node` (``compliance_estimator``): observations in, the compliance estimate out
- :mod:`.server_node` (``deformation_server``): force and displacement queries answered on the ROI model
- :mod:`.scanner_node` (``phantom_scanner``): a full model palpated and observed, for demos and tests

Each executable module (:mod:`.compliance_estimator`, :mod:`.deformation_server`, :mod:`.phantom_scanner`)
imports only :mod:`cbc_ros.ros.runtime.startup` before its ``main`` runs.  May import everything below.
"""
