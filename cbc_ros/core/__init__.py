"""Numerical core: the finite-element model, sparse solvers, scenes, observations and the CBC method.

Pure numpy/scipy/meshio; this package never imports rclpy (nor anything of :mod:`cbc_ros.ros`).  Its
sub-packages are layers, each importing only the ones before it (``test/test_layout.py`` checks it):

========================  =====================================================================
:mod:`.fem`               meshes and their files, node sets, point location, materials, assembly,
                          sub-models, rigid-body modes
:mod:`.linalg`            sparse direct and iterative solvers, low-rank updates, Gauss-Newton
:mod:`.scene`             a body with its ROI: models, configuration, frame, interface surface,
                          interactions (palpation, noise, needle), conventional boundaries
:mod:`.observations`      observation layouts and their streamed statistics
:mod:`.cbc`               the method: compliance, exact condensation, estimators, padding model,
                          the ROI solve, the estimator registry
========================  =====================================================================

Modules are imported from their own paths (``from cbc_ros.core.cbc.roi import RoiSolver``); the
packages re-export nothing.
"""
