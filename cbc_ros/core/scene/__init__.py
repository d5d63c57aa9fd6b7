"""A body with its region of interest: the models the method works on.

- :mod:`.model`: :class:`~.model.Scene` (a full model with an ROI inside it) and
  :class:`~.model.RoiModel` (the ROI alone, with its interface and held nodes)
- :mod:`.config`: scenes and ROIs from a configuration dictionary, the conventional boundaries
- :mod:`.frame`: the ROI's own frame (``up`` and the horizontal axes) and face groups in it
- :mod:`.surface`: the ROI's interface surface and its coarse version
- :mod:`.interactions`: palpation directions, observation noise, the needle load
- :mod:`.changes`: the same ROI on a changed body (exterior scaled, or held at extra nodes)

May import :mod:`cbc_ros.core.fem` and :mod:`cbc_ros.core.linalg`.
"""
