"""What the nodes run on, apart from the node classes themselves.

- :mod:`.startup` (signals before the slow imports) and :mod:`.plumbing` (QoS profiles, the batch
  worker, a node's ``main``)
- :mod:`.params`: parameter declaration and the scene parameters
- :mod:`.state`, :mod:`.persist`, :mod:`.journal`: the estimator's state file and observation journal
- :mod:`.fit_loop`: the estimator's fits on its worker; :mod:`.bounds`: plausibility bounds of messages;
  :mod:`.overload`: lost-message counting; :mod:`.diagnostics`: ``/diagnostics``
- :mod:`.publishers`: the latched ``roi`` cloud and the deformation marker; :mod:`.scan`: what one scan of
  the phantom scanner observes (the full model, the tracker's noise, the probe's force sensor)
- :mod:`.rebuild`: the server's rebuild rate limit; :mod:`.provenance`: whose compliance it adopts

May import rclpy, :mod:`cbc_ros.ros.msgs` and :mod:`cbc_ros.core`; never the nodes.
"""
