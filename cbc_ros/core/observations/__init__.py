"""What an estimator is fed: observation layouts and their streamed statistics.

- :mod:`.layout`: :class:`~.layout.Layout` (observed points, at nodes or between them), the checks an
  observation must pass, surface nodes and tracker layouts
- :mod:`.plausible`: the bounds, relative to the ROI's size, that keep absurd values out of the statistics
- :mod:`.stats`: the output-error statistics streamed per probe set and layout

May import :mod:`cbc_ros.core.fem`, :mod:`cbc_ros.core.linalg` and :mod:`cbc_ros.core.scene`.
"""
