"""Sparse linear algebra for stiffness systems: factorise once, solve many times.

- :mod:`.solve`: :class:`~.solve.LinearSolver` (prescribed DOFs, reactions, extra prescribed DOFs through
  a Schur complement), :func:`~.solve.factorize`, :class:`~.solve.ResponseCache`
- :mod:`.cholesky` and :mod:`.ordering`: the supernodal Cholesky and its nested-dissection ordering
- :mod:`.iterative` and :mod:`.twolevel`: preconditioned conjugate gradients for systems too large to
  factorise
- :mod:`.lowrank`: a sparse matrix plus a low-rank term, through the Woodbury identity
- :mod:`.gauss_newton`: the bounded Gauss-Newton iteration of the output-error fits

May import numpy, scipy and :mod:`cbc_ros.core.fem` (the rigid-body modes of a node set are the
near-null space of the iterative solvers); knows nothing of ROIs, scenes or CBC.
"""
