"""The compliance-boundary-condition method: the ROI's border springs, estimated and used.

- :mod:`.compliance`: :class:`~.compliance.Compliance` (node-wise springs) and
  :class:`~.compliance.CoupledCompliance`, their files
- :mod:`.condensation`: the exact compliance of a full model (ground truth)
- :mod:`.estimators` and :mod:`.output_error`: the paper's equation-error estimators and the
  output-error fits in displacement space
- :mod:`.padding`, :mod:`.padding_basis`, :mod:`.padding_fit`: the default model class (condensed virtual
  paddings) and its fit
- :mod:`.probe_force`: the probe's reaction force as the ROI model predicts it, its misfit against a force
  sensor and the rule that weighs it against the displacements (:func:`~.probe_force.force_factor`)
- :mod:`.roi`: :class:`~.roi.RoiSolver`, the ROI solve ``(K + C) u = f`` under CBC or conventional
  boundaries
- :mod:`.responses`: precomputed response columns on a loadable node set; :mod:`.cases`: the load cases of
  one query (batches, contact-only answers) answered by them or by the solve
- :mod:`.change`: :class:`~.change.ChangeDetector`, an estimator watched for changes of the body
  (prediction residual, drop / down-weight / warn)
- :mod:`.registry`: estimators by name; :mod:`.assumptions`: what each one requires; :mod:`.guard`:
  plausibility of an estimate

The top layer of the core: may import every other sub-package of :mod:`cbc_ros.core`.
"""
