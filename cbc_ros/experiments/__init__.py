"""The paper's experiments (Table I, Fig. 3) on the 2D and 3D phantoms and the synthetic pelvis, and the
package's own on every shipped scene.

Run ``python -m cbc_ros.experiments {table1,fig3,all,coverage,tracking,forces,uncertainty} --out DIR``.
Modules: ``scenes`` (models, probe surfaces, conventional baselines from
:func:`cbc_ros.core.scene.config.conventional_boundary`, ground truth), ``probes`` (probe layouts and probe
nodes; the palpation directions, noise and needle load themselves are :mod:`cbc_ros.core.scene.interactions`),
``evaluation`` (fits and noise draws shared by the experiments), ``table1`` and ``fig3`` (the paper's),
``coverage`` (partial observations), ``tracking`` and ``bodies`` (change detection when the body changes
mid-stream), ``forces`` (force queries at unobserved sites), ``uncertainty`` (calibration of the predictive
uncertainty) and ``probe_policy`` (where to palpate next), ``report`` and ``plots`` (markdown, JSON, PNG).
Estimators are looked up by name in :mod:`cbc_ros.core.cbc.registry`, so every registered estimator becomes a
column.
"""
