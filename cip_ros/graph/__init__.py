"""The graph's description: which nodes run, with which parameters and names (ROS-free).

The launch files, the composed executables (sim_graph, rig_graph) and the tests' process
starter all read ``cip_ros.graph.description``, so the tests start what the launch file
starts.
"""
