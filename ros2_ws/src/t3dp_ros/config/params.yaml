# Parameters of every t3dp node, one section per node name (`/**/<node>` matches the node in any namespace).
#
#   t3dp up --config config/params.yaml [--twin reach] [--bundle B]      # one supervised process per node
#   ros2 launch t3dp_ros t3dp.launch.py params_file:=/path/to/params.yaml # one process per node (apt ROS 2)
#   python -m t3dp_nodes.policy_node --ros-args --params-file config/params.yaml
#
# Units are in the comments. Values here are the nodes' defaults unless noted; `t3dp up` overrides a few
# (policy.bundle from --bundle, language.text_encoder = the policy's bundle, use_sim_time with --twin, ...).
# Paths: relative paths are resolved against the working directory of the process.
#   calibration_file (perception): REQUIRED on the robot: the file `t3dp calib` wrote, e.g.
#     calibration_file: /home/robot/t3dp/calibration/d435i_piper.yaml
#   Unset, perception refuses to configure, except with use_sim_time (the twin, a replayed twin bag), where it
#   uses calibration/twin_d435i.yaml. viz (display only) defaults to the twin's file.

/**/perception:
  ros__parameters:
    cloud_topic: /camera/camera/depth/color/points   # D435i cloud (camera_depth_optical_frame, m)
    joint_state_topic: /joint_states_single          # AgileX driver feedback (rad, gripper m)
    driver_joint_names: piper_ros  # piper_ros (joint1..6 + gripper) | piper_ros_2024 (joint0..6, the 2024 branches)
    max_state_age_ms: 100.0      # largest |joint state stamp - cloud stamp| paired [ms]
    max_rate_hz: 10.0            # clouds processed at most this often [Hz]: the control rate (30 fps camera: every third)
    num_points: 512              # points per observation (must match the policy)
    min_points: 64               # fewer workspace points = rejected cloud
    voxel_size: 0.004            # voxel pre-filter edge [m], 0 = off
    fps_seed: 0                  # farthest point sampling start seed
    status_period_s: 2.0         # same problem reported at most once per period [s]
    autostart: true              # standalone main(): configure + activate

/**/language:
  ros__parameters:
    task: move_pill_bottle       # template + feasible region instructions must follow (t3dp up: the twin's / bundle's task)
    text_encoder: minilm         # a bundle folder (its trained text side) or an encoder; t3dp up sets the policy's bundle
    cache_size: 64               # instructions whose embeddings are kept
    status_period_s: 2.0
    autostart: true

/**/policy:
  ros__parameters:
    bundle: ""                   # policy bundle folder (required: here, --bundle, or -p bundle:=...)
    observation_topic: /t3dp/observation
    embedding_topic: /t3dp/instruction_embedding
    chunk_topic: /t3dp/action_chunk
    max_observation_age_ms: 500.0  # older observations (node clock - stamp) are refused [ms]; 0 = off
    obs_spacing_ms: -1.0         # observation history spacing [ms]; -1 = the bundle's (period x obs_stride), 0 = consecutive
    first_point: current         # chunk point 0 = the current step's action (DP3 execution) | sequence
    replan_every: -1             # new chunk every N control periods; -1 = bundle n_action_steps (8), 1 = every observation
    lead_steps: -1               # plan the next chunk N periods early; -1 = from the measured camera-to-chunk latency
    consistency: 1.0             # pull each chunk toward the previous one over their overlap (inpainting), 0 .. 1; 0 = off (DP3)
    consistency_on: gripper      # what is pulled: gripper (the opening) | all (every joint)
    on_refusal: hold             # rejected instruction / refused embedding: hold the arm | keep the previous one
    seed: 0                      # DDIM noise seed per chunk; -1 = fresh noise
    torch_threads: 1             # policy intra-op threads (leave cores to perception)
    inference: onnx              # denoiser: onnx (ONNX Runtime, fastest on a CPU), traced (TorchScript, bit-identical at cpu widths) or eager
    watch_nodes: perception      # liveliness watched (/t3dp/alive/<node>, 0.5 s lease): a dead one is reported; perception,language adds the language node
    status_period_s: 2.0
    autostart: true

/**/bridge:
  ros__parameters:
    control_rate_hz: 10.0        # command rate [Hz] = 1 / the bundle's control period
    n_execute: 8                 # actions executed per chunk (the first ones)
    chunk_length: 16             # points a chunk must have
    max_step_rad: 0.1            # largest joint target change per command [rad]
    max_step_gripper_m: 0.07     # largest gripper opening change per command [m] (the full stroke)
    chunk_timeout_ms: 1500.0     # chunks older than this are not executed [ms]
    state_timeout_ms: 100.0      # joint states older than this trip the watchdog [ms]
    max_tracking_rad: 0.3        # command this far from the measured arm -> step from measured [rad]
    period_tolerance: 0.05       # relative tolerance on the chunk's time_from_start spacing
    state_limit_tolerance_rad: 0.05  # a joint reading further outside the limits is impossible: hold [rad]
    state_jump_tolerance_rad: 0.1   # a reading that moved faster than the joints can, plus this, jumped: drop motion [rad]
    follow_tolerance_rad: 0.3    # an arm joint this far from its command ...
    follow_timeout_ms: 1000.0    # ... for this long: status error "the arm does not follow" [rad, ms]
    upstream_timeout_ms: 1500.0  # no chunk this long while enabled: status warning (dead policy / perception) [ms]
    schedule: timed              # tick executes the chunk point due now (timed) | one after the other from arrival (sequential)
    blend_steps: 0               # commands after a chunk switch cross-faded with the previous chunk
    substeps: 1                  # commands per control period, interpolated (5 = 50 Hz: continuous motion on the real arm)
    command_topic: /joint_ctrl_single    # the AgileX driver's command input; NEVER /joint_states
    joint_state_topic: /joint_states_single  # piper_sdk backend: the bridge publishes the arm's state here
    backend: piper_ros           # piper_ros (AgileX ROS driver on command_topic) | piper_sdk (the bridge drives can_port itself)
    can_port: can0               # piper_sdk backend: the arm's CAN interface (sudo ip link set can0 up type can bitrate 1000000)
    driver_joint_names: piper_ros  # piper_ros (joint1..6 + gripper) | piper_ros_2024 (joint0..6, the 2024 branches)
    driver_speed_percent: 0      # the driver's speed per command (velocity[6], 1..100 %); 0 = the driver's default
    watch_nodes: policy,perception  # liveliness watched (/t3dp/alive/<node>, 0.5 s lease): one that dies -> error within ~0.5 s, hold until back + a fresh chunk; "" = none
    status_period_s: 2.0
    autostart: true              # configure + activate; the bridge stays DISABLED until /t3dp/enable

/**/twin:
  ros__parameters:
    task: reach                  # twin scene (t3dp up --twin TASK overrides)
    spec: ""                     # target "x,y" or "x,y,z" [m, base_link]; empty = from instruction
    instruction: ""              # instruction whose target the episode evaluates
    start: ""                    # object start "x,y,yaw" [m, m, rad]; empty = drawn with the episode seed
    seed: 0                      # episode k uses seed + k
    episodes: 1                  # episodes to evaluate; 0 = forever
    episode_s: 0.0               # sim duration of an episode [s]; 0 = task default
    end_on_success: true         # an episode ends once the task held success 0.3 s (as the twin evaluator's)
    joint_state_rate_hz: 50.0    # joint states / physics ticks [Hz sim time]
    camera_rate_hz: 10.0         # clouds [Hz sim time]
    reset_pause_s: 2.0           # sim time skipped at each episode reset [s] (no plan of one episode runs in the next)
    real_time_factor: 1.0        # sim time per wall time; 0 = as fast as possible
    max_ticks_per_callback: 10   # catch-up ticks per late timer callback
    start_time_s: 1.0            # sim time of the first tick [s]
    camera_noise: false          # D435i depth-noise model
    cloud_reliable: true         # reliable clouds, as realsense-ros
    publish_clock: true          # /clock for use_sim_time nodes
    cloud_topic: /camera/camera/depth/color/points
    joint_state_topic: /joint_states_single
    command_topic: /joint_ctrl_single
    status_period_s: 2.0
    autostart: true

/**/viz:
  ros__parameters:
    rrd: ""                      # .rrd output file (t3dp up --rrd FILE)
    spawn: false                 # spawn a live Rerun viewer
    connect_url: ""              # or stream to a running viewer (gRPC URL)
    raw_every: 3                 # log every n-th raw cloud
    raw_decimation: 8            # keep every n-th raw point
    cloud_topic: /camera/camera/depth/color/points
