# SPDX-License-Identifier: BSD-3-Clause
# The sim bridge node's parameters (sim_bridge/node.py), in the format of generate_parameter_library
# with the additions described in flexbase_control/ros/schema.py. The scenario parameters mean the
# same to the offline experiment (sim_bridge/scenario.py, sim_bridge/camera.py), which validates
# them itself; test/test_schemas.py checks that the defaults agree.
sim_bridge:
  scenario:
    type: string
    default_value: disturbance
    read_only: true
    description: "release (Section VI: the held base let go) or disturbance (Section V: a force on the
      end-effector)"
    validation:
      one_of<>: [[release, disturbance]]
  model_file:
    type: string
    default_value: miro_flexbase_3d.xml
    read_only: true
    description: MJCF model (a path or a shipped model name)
    validation:
      not_empty<>: []
    constraints: an MJCF file that loads
  stiffness:
    type:
      type: string
      default_value: linear
      read_only: true
      description: the base spring
      validation:
        one_of<>: [[linear, cubic]]
    k_n_per_m:
      type: double_array
      default_value: 2260.0
      dynamic_typing: true
      unit: N/m
      read_only: true
      description: spring stiffness (one value, or one per base axis)
      validation:
        gt<>: [0.0]
      constraints: one value or one per base axis; the spring carries the robot
    c_per_m2:
      type: double_array
      dynamic_typing: true
      unit: 1/m^2
      read_only: true
      description: cubic spring's hardening coefficient (one value, or one per base axis)
      only_when: {stiffness.type: cubic}
      validation:
        gt_eq<>: [0.0]
      constraints: set for a cubic spring (only)
  guide_viscous_ns_per_m:
    type: double
    unit: N s/m
    read_only: true
    description: "viscous friction of each base joint (unset: the model file's damping)"
    validation:
      gt_eq<>: [0.0]
  guide_stiction_n:
    type: double
    unit: N
    read_only: true
    description: "stiction (Coulomb) friction of each base joint (unset: the model file's frictionloss)"
    validation:
      gt_eq<>: [0.0]
  mass_scale:
    base:
      type: double
      default_value: 1.0
      read_only: true
      description: "factor on the base body's mass and inertia of the model file (a model error the controller does
        not know; 1: none)"
      validation:
        gt<>: [0.0]
    arm:
      type: double
      default_value: 1.0
      read_only: true
      description: "factor on the mass and inertia of every body the base carries (the arm; a model error the
        controller does not know; 1: none)"
      validation:
        gt<>: [0.0]
  initial:
    q_m_rad:
      type: double_array
      default_value: [0.0, 0.6, 0.0, 1.6, 0.0, 0.9, 0.0]
      unit: rad
      read_only: true
      description: initial arm joint positions
      validation:
        not_empty<>: []
      constraints: one value per arm joint of the model, within the joint limits
    base_offset_m:
      type: double_array
      unit: m
      read_only: true
      description: "initial base position relative to its rest point b_rest, per base axis (unset: zeros)"
      constraints: one value per base axis
  release:
    time_s:
      type: double
      default_value: 0.5
      unit: s
      read_only: true
      description: when the held base is let go
      only_when: {scenario: release}
      validation:
        gt_eq<>: [0.0]
  disturbance:
    start_s:
      type: double
      default_value: 5.0
      unit: s
      read_only: true
      description: the end-effector force acts for t > start_s
      only_when: {scenario: disturbance}
    amplitude_n:
      type: double
      default_value: 10.0
      unit: N
      read_only: true
      description: force amplitude
      only_when: {scenario: disturbance}
    direction:
      type: double_array
      default_value: [0.0, 0.0, 1.0]
      read_only: true
      description: force direction (normalised)
      only_when: {scenario: disturbance}
      validation:
        not_empty<>: []
        fixed_size<>: [3]
      constraints: not the zero vector
    omega_rad_s:
      type: double
      unit: rad/s
      read_only: true
      description: "force frequency (unset: sqrt(2260 N/m / m) as in Eq. (26))"
      only_when: {scenario: disturbance}
    frame:
      type: string
      default_value: world
      read_only: true
      description: frame of the direction
      only_when: {scenario: disturbance}
      validation:
        one_of<>: [[world, ee]]
  camera:
    rate_hz:
      type: double
      default_value: 1000.0
      unit: Hz
      read_only: true
      description: camera sampling rate
      validation:
        gt<>: [0.0]
    noise_std_m:
      type: double
      default_value: 0.0005
      unit: m
      read_only: true
      description: "white measurement noise per axis (standard deviation; 0: a perfect camera)"
      validation:
        gt_eq<>: [0.0]
    latency_s:
      type: double
      default_value: 0.001
      unit: s
      read_only: true
      description: delay from capture to delivery
      validation:
        gt_eq<>: [0.0]
    dropout_rate_hz:
      type: double
      default_value: 0.0
      unit: Hz
      read_only: true
      description: dropout burst onsets per second
      validation:
        gt_eq<>: [0.0]
    dropout_burst_s:
      type: double
      default_value: 0.05
      unit: s
      read_only: true
      description: length of a dropout burst
      validation:
        gt<>: [0.0]
    outlier_probability:
      type: double
      default_value: 0.0
      read_only: true
      description: probability of an outlier
      validation:
        bounds<>: [0.0, 1.0]
    outlier_magnitude_m:
      type: double
      default_value: 0.05
      unit: m
      read_only: true
      description: displacement of an outlier
      validation:
        gt_eq<>: [0.0]
    seed:
      type: int
      default_value: 0
      read_only: true
      description: seed of the camera's random streams
      validation:
        gt_eq<>: [0]
    forced_dropouts:
      type: double_array
      unit: s
      read_only: true
      description: "scripted dropout windows [start_s, end_s, start_s, end_s, ...] in simulated time (unset or []:
        none)"
      constraints: pairs, each start before its end
  rate_hz:
    type: double
    default_value: 3000.0
    unit: Hz
    read_only: true
    description: physics and /joint_states rate (the torque interface)
    validation:
      gt<>: [0.0]
    constraints: physics (rate_hz times substeps) at 3 kHz or faster
  substeps:
    type: int
    default_value: 1
    read_only: true
    description: physics steps per control period
    validation:
      gt_eq<>: [1]
  pacing:
    type: string
    default_value: realtime
    read_only: true
    description: "realtime (wall-clock deadlines, like hardware) or lockstep (waits for the answers;
      repeatable)"
    validation:
      one_of<>: [[realtime, lockstep]]
  command_timeout_s:
    type: double
    default_value: 0.005
    unit: s
    read_only: true
    description: a command older than this is replaced by zero torque (wall time when realtime, simulated time
      when lockstep)
    validation:
      gt<>: [0.0]
  sim_time:
    type: bool
    default_value: true
    read_only: true
    description: publish /clock and stamp everything with simulation time (the other nodes then run with
      use_sim_time)
    constraints: true for lockstep pacing
  base_truth_rate_hz:
    type: double
    default_value: 1000.0
    unit: Hz
    read_only: true
    description: rate of /flexbase/sim/base_truth (at least; a divisor of rate_hz is exact)
    validation:
      gt<>: [0.0]
    constraints: at most rate_hz
  duration_s:
    type: double
    default_value: 0.0
    unit: s
    read_only: true
    description: "stop and exit after this much simulated time (0: run until stopped)"
    validation:
      gt_eq<>: [0.0]
  start_on_command:
    type: bool
    default_value: true
    read_only: true
    description: "realtime: hold t = 0 until the first valid command (lockstep always does)"
  lockstep:
    command_wait_s:
      type: double
      default_value: 1.0
      unit: s
      read_only: true
      description: wall time to wait for the answer to a joint state before counting a timeout
      validation:
        gt<>: [0.0]
    joint_state_subscribers:
      type: int
      default_value: 2
      read_only: true
      description: start once this many nodes subscribe to /joint_states (controller and estimator; 3 with a
        recorder)
      validation:
        gt_eq<>: [1]
    wait_for_estimator:
      type: bool
      default_value: true
      read_only: true
      description: wait for the estimator's answer to each marker
    estimator_wait_s:
      type: double
      default_value: 1.0
      unit: s
      read_only: true
      description: wall time to wait for the estimator's answer before counting a timeout
      validation:
        gt<>: [0.0]
  joints:
    type: string_array
    default_from: model
    read_only: true
    description: joint order of the commands and of /joint_states
    constraints: the model's arm joints, each once
  autostart:
    type: bool
    default_value: true
    read_only: true
    description: "configure and activate at start (false: wait in unconfigured for the lifecycle transitions)"
  allow_unknown_parameters:
    type: bool
    default_value: false
    read_only: true
    description: "a parameter the files give this node that it does not declare (a typo), or one in /** that no node declares, is logged as a warning instead of refused"
