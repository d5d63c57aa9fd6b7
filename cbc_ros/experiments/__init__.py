"""The paper's experiments (Table I, Fig. 3) on the 2D and 3D phantoms and the synthetic pelvis.

Run ``python -m cbc_ros.experiments {table1,fig3,all,coverage,tracking} --out DIR``.  Modules: ``scenes`` (models, probe
surfaces, conventional baselines from :func:`cbc_ros.core.scene.config.conventional_boundary`, ground truth),
``interactions`` (probe layouts and probe nodes; the palpation directions, noise and needle load
themselves are :mod:`cbc_ros.core.scene.interactions`), ``table1`` and ``fig3`` (the experiments), ``coverage`` (partial observations), ``tracking`` and
``bodies`` (change detection when the body changes mid-stream), ``report`` (markdown,
JSON, PNG).  Estimators are looked up by name in :mod:`cbc_ros.core.cbc.registry`, so every registered
estimator becomes a column.
"""
