# examples/arm4.yaml in a ROS 2 robot: the four simulated AK actuators behind
# ros2_control's topic-based hardware interface (docs/ros2.md).
#   pip install ".[ros2]"
#   canplug run examples/ros2_arm4.yaml --ros2
# canplug publishes /robot_joint_states (every cycle), /dynamic_joint_states and
# /diagnostics, and takes /robot_joint_commands from the ROS 2 machine's
# joint_state_topic_hardware_interface/JointStateTopicSystem (its URDF names the
# joints j1 to j4). Until a joint's first command it is limp (its zero command);
# when the command publisher goes away the watchdog applies (exit motor mode).
# No ROS 2 at hand: python -m canplug.ros2.peer --domain 0 --drive j1=0.5,j2=-0.3
# plays the interface from another terminal.
bus:
  name: arm
  interface: virtual
  channel: canplug-ros2-arm4
  bitrate: 1000000
loop:
  rate_hz: 1000
tx:
  inter_frame_delay_us: 0
  frame_timeout_ms: 1
devices:
  - name: shoulder_yaw
    type: cubemars_ak80_9
    node_id: 1
    joint: j1
    sim: {rx_fifo: 2, parse_time_us: 150, reply_latency_us: 200}
  - name: shoulder_pitch
    type: cubemars_ak10_9
    node_id: 2
    joint: j2
    sim: {rx_fifo: 2, parse_time_us: 150, reply_latency_us: 200}
  - name: elbow
    type: cubemars_ak70_10
    node_id: 3
    joint: j3
    sim: {rx_fifo: 2, parse_time_us: 180, reply_latency_us: 250}
  - name: wrist
    type: cubemars_ak60_6
    node_id: 4
    joint: j4
    sim: {rx_fifo: 2, parse_time_us: 120, reply_latency_us: 150}
ros2:
  # domain_id: 0                    # unset: ROS_DOMAIN_ID, else 0
  # namespace: /arm                 # the node would be /arm/canplug
  joint_states_topic: /robot_joint_states
  joint_commands_topic: /robot_joint_commands
  dynamic_joint_states_hz: 50
  diagnostics_hz: 1
  # command_timeout_ms: 100         # only for a controller that streams its commands
  # The MIT command's gains, which a JointState cannot carry: each joint takes
  # them with its first command (position from the command topic).
  gains:
    j1: {kp: 20, kd: 1}
    j2: {kp: 40, kd: 2}
    j3: {kp: 30, kd: 1.5}
    j4: {kp: 15, kd: 0.8}
simulate: true
