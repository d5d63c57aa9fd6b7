"""The paper's experiments (Table I, Fig. 3) on the 2D and 3D phantoms and the synthetic pelvis.

Run ``python -m cbc_ros.experiments {table1,fig3,all} --out DIR``.  Modules: ``scenes`` (models, ROI
faces, conventional baselines, ground truth), ``interactions`` (palpation directions, probe nodes,
observation noise, the needle load), ``table1`` and ``fig3`` (the experiments), ``report`` (markdown,
JSON, PNG).  Estimators are looked up by name in :mod:`cbc_ros.core.registry`, so every registered
estimator becomes a column.
"""
