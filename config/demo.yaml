# t3dp demo: what differs from config/params.yaml, layered over it (t3dp up --config config/params.yaml
# --config config/demo.yaml runs the same graph). The bridge, policy and perception keep the shipped values, as on
# the robot. Only the twin's clock differs: half real time leaves a 2-core machine room for the graph's latency, so
# a chunk reaches the bridge within the one control period the twin evaluation charges (ROBOT_LATENCY_STEPS).
/**/twin:
  ros__parameters:
    real_time_factor: 0.5
