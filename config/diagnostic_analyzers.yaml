# Analyzers of diagnostic_aggregator's aggregator_node (a node named "analyzers", in the root
# namespace; it reads /diagnostics and publishes /diagnostics_agg):
#
#   ros2 run diagnostic_aggregator aggregator_node --ros-args \
#       --params-file "$(ros2 pkg prefix cip_ros)/share/cip_ros/config/diagnostic_analyzers.yaml"
#
# Each cip_ros node names its status "<node>: <task>", as diagnostic_updater does
# ("controller: balance", "rig_bridge: device"); the groups match on the "<node>:" prefix.
# A status that no group matches goes to the aggregator's "Other" group.
analyzers:
  ros__parameters:
    path: cip_ros
    loop:
      type: diagnostic_aggregator/GenericAnalyzer
      path: Loop
      startswith: ['encoder_driver:', 'state_estimator:', 'controller:', 'stepper_driver:']
    hardware:
      type: diagnostic_aggregator/GenericAnalyzer
      path: Hardware
      startswith: ['rig_bridge:', 'plant_sim:']
    recording:
      type: diagnostic_aggregator/GenericAnalyzer
      path: Recording
      startswith: ['recorder:']
