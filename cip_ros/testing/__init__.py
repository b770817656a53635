"""Testing cip_ros and nodes of one's own against the simulated rig (docs/testing.md).

``plugin`` is the pytest plugin (fixtures ``cip_graph``, ``cip_graph_realtime``);
``graph_run`` runs the composed graph with a test's nodes and records it; ``results``
reads the bag into a :class:`~cip_ros.testing.results.RunResult` with assertions that say
why; ``synthetic`` writes loop bags with known signals (ROS-free).
"""
