# SPDX-License-Identifier: BSD-3-Clause
# The estimator node's parameters (flexbase_control/ros/estimator.py), in the format of
# generate_parameter_library with the additions described in flexbase_control/ros/schema.py.
# The filter's settings are the fields of flexbase_control.core.estimation.EstimatorConfig, under
# their own names; that class validates them itself offline (test/test_schemas.py checks the two agree).
estimator:
  model_file:
    type: string
    default_value: miro_flexbase_3d.xml
    read_only: true
    description: robot model, MJCF or URDF (a path or a shipped model's name)
    validation:
      not_empty<>: []
    constraints: an MJCF or URDF file that loads
  robot_description:
    type: string
    default_value: ""
    read_only: true
    description: "the robot's URDF as text, as robot_state_publisher is given it (empty: model_file is the model;
      given, it is, and model_file is not read)"
    constraints: a URDF that loads (not xacro)
  robot:
    base_joints:
      type: string_array
      default_value: [""]
      read_only: true
      description: 'the base''s prismatic (MJCF slide) joints, 1 to 3, in chain order ([] or [""]: the model''s:
        the MJCF''s base body''s joints, or the prismatic joints a URDF''s chain starts with)'
      constraints: joints of the model, first in its chain, each once
    arm_joints:
      type: string_array
      default_value: [""]
      read_only: true
      description: 'the arm''s revolute joints in chain order ([] or [""]: every joint but the base''s); joints of
        neither list (a gripper''s) are locked at 0'
      constraints: revolute joints of the model after the base, in its order, each once
    ee_frame:
      type: string
      default_value: ""
      read_only: true
      description: "the end-effector frame (empty: the MJCF's flexbase_ee_site; for a URDF, ee)"
      constraints: a frame of the model that moves with the arm
    elbow_joint:
      type: string
      default_value: ""
      read_only: true
      description: "the joint of the task's elbow coordinate (empty: the MJCF's flexbase_elbow_joint; for a URDF,
        joint3)"
      constraints: one of the arm joints
    rotor_inertia_kgm2:
      type: double_array
      unit: kg m^2
      read_only: true
      description: "reflected rotor inertia per arm joint, added to M's diagonal (unset or []: the MJCF's armature;
        a URDF cannot hold it, so a URDF model needs it: 0 where the drives have none)"
      validation:
        gt_eq<>: [0.0]
      constraints: one value per arm joint
  stiffness:
    type:
      type: string
      default_value: linear
      read_only: true
      description: the base spring of the filter's model
      validation:
        one_of<>: [[linear, cubic]]
    k_n_per_m:
      type: double
      default_value: 2260.0
      unit: N/m
      read_only: true
      description: spring stiffness k (the filter needs no rest point)
      validation:
        gt<>: [0.0]
    c_per_m2:
      type: double
      default_value: 0.0
      unit: 1/m^2
      read_only: true
      description: cubic hardening c
      only_when: {stiffness.type: cubic}
      validation:
        gt_eq<>: [0.0]
  kind:
    type: string
    default_value: model
    read_only: true
    description: "filter: model (the base dynamics (8c), (10); Kalman filter, EKF for a nonlinear spring) or
      model_free (constant acceleration)"
    validation:
      one_of<>: [[model, model_free]]
  measurement_std_m:
    type: double
    default_value: 0.0005
    unit: m
    read_only: true
    description: camera noise per axis (standard deviation)
    validation:
      gt<>: [0.0]
  force_noise_n_sqrt_s:
    type: double
    default_value: 0.5
    unit: N sqrt(s)
    read_only: true
    description: white force on the momentum (model filter)
    validation:
      gt_eq<>: [0.0]
    constraints: with kind model, not 0 together with external_force_walk_n_per_sqrt_s
  external_force_walk_n_per_sqrt_s:
    type: double
    default_value: 5.0
    unit: N/sqrt(s)
    read_only: true
    description: random walk of the unmodelled external force (friction, pushes; model filter)
    validation:
      gt_eq<>: [0.0]
  accel_walk_m_per_s2_per_sqrt_s:
    type: double
    default_value: 15.0
    unit: m/s^2/sqrt(s)
    read_only: true
    description: random walk of the acceleration (model_free filter)
    validation:
      gt_eq<>: [0.0]
    constraints: "> 0 with kind model_free"
  gate_probability:
    type: double
    default_value: 0.99999
    read_only: true
    description: probability that a good measurement passes the Mahalanobis outlier gate
    validation:
      gt<>: [0.0]
      lt<>: [1.0]
  gate_chi2:
    type: double
    read_only: true
    description: "Mahalanobis gate threshold d^2 (unset: from gate_probability)"
    validation:
      gt<>: [0.0]
  degraded_timeout_s:
    type: double
    default_value: 0.01
    unit: s
    read_only: true
    description: health 'degraded' when the last accepted marker is older than this
    validation:
      gt<>: [0.0]
    constraints: below lost_timeout_s
  lost_timeout_s:
    type: double
    default_value: 0.25
    unit: s
    read_only: true
    description: health 'lost' when the last accepted marker is older than this
    validation:
      gt<>: [0.0]
    constraints: above degraded_timeout_s
  reinit_after_gated_s:
    type: double
    default_value: 0.03
    unit: s
    read_only: true
    description: markers gated without a break this long re-initialise the filter
    validation:
      gt<>: [0.0]
  max_future_s:
    type: double
    default_value: 0.002
    unit: s
    read_only: true
    description: "stamps further than this ahead of now are refused (0: none ahead)"
    validation:
      gt_eq<>: [0.0]
  history_s:
    type: double
    default_value: 0.05
    unit: s
    read_only: true
    description: "late markers within this are used at their own time; older stamps are refused (0: every late
      marker)"
    validation:
      gt_eq<>: [0.0]
  initial_std_b_dot_m_per_s:
    type: double
    default_value: 1.0
    unit: m/s
    read_only: true
    description: initial standard deviation of b-dot
    validation:
      gt<>: [0.0]
  initial_std_external_force_n:
    type: double
    default_value: 10.0
    unit: N
    read_only: true
    description: initial standard deviation of the external force (model filter)
    validation:
      gt<>: [0.0]
  initial_std_accel_m_per_s2:
    type: double
    default_value: 20.0
    unit: m/s^2
    read_only: true
    description: initial standard deviation of the acceleration (model_free filter)
    validation:
      gt<>: [0.0]
  jump_model:
    type: string
    default_value: imm
    read_only: true
    description: "how the external force follows jumps: imm (a steady and a jump model mixed by filterpy's IMMEstimator) | adaptive (the walk raised while the innovations stay one-signed) | none"
    validation:
      one_of<>: [[imm, adaptive, none]]
  jump_force_walk_n_per_sqrt_s:
    type: double
    default_value: 500.0
    unit: N/sqrt(s)
    read_only: true
    description: random walk of the external force while it jumps (model filter)
    validation:
      gt<>: [0.0]
  jump_window_s:
    type: double
    default_value: 0.005
    unit: s
    read_only: true
    description: "adaptive: time constant of the innovations' mean"
    validation:
      gt<>: [0.0]
  jump_false_alarm_probability:
    type: double
    default_value: 0.0001
    read_only: true
    description: "adaptive: probability that a right model raises the walk"
    validation:
      gt<>: [0.0]
      lt<>: [1.0]
  jump_rate_hz:
    type: double
    default_value: 0.001
    unit: Hz
    read_only: true
    description: "imm: expected switches from the steady to the jump model per second"
    validation:
      gt<>: [0.0]
  jump_dwell_s:
    type: double
    default_value: 0.1
    unit: s
    read_only: true
    description: "imm: mean time in the jump model"
    validation:
      gt<>: [0.0]
  imm_backend:
    type: string
    default_value: filterpy
    read_only: true
    description: "imm: who runs the IMM: filterpy (its IMMEstimator over two KalmanFilter) | compiled (the same equations as numba kernels, flexbase_control/core/estimation_imm.py; about a fifth of the time per marker)"
    validation:
      one_of<>: [[filterpy, compiled]]
  static_start_s:
    type: double
    default_value: 0.02
    unit: s
    read_only: true
    description: "markers showing a base at rest for this long start the filter from rest: b their mean, b-dot 0, f_ext balancing F(b) (0: off)"
    validation:
      gt_eq<>: [0.0]
  base_frame_id:
    type: string
    default_value: world
    read_only: true
    description: frame_id of the published estimates
    validation:
      not_empty<>: []
  marker_frame_id:
    type: string
    default_value: world
    read_only: true
    description: "expected frame_id of the marker poses (empty: any)"
  marker_origin_m:
    type: double_array
    unit: m
    read_only: true
    description: "world position of the base body origin at b = 0, the marker at rest (unset or []: from the
      model)"
    validation:
      fixed_size<>: [3]
  idle_publish_period_s:
    type: double
    default_value: 0.005
    unit: s
    read_only: true
    description: while no marker reaches the filter, publish the prediction this often
    validation:
      gt<>: [0.0]
  query_grid_s:
    type: double
    default_value: 0.0001
    unit: s
    read_only: true
    description: "the prediction time is now rounded up to this grid after the filter's time, so the filter
      reuses its discretisations (0: exactly now)"
    validation:
      bounds<>: [0.0, 0.001]
  clock_jump_tolerance_s:
    type: double
    default_value: 0.01
    unit: s
    read_only: true
    description: a clock jumping back further than this resets the filter
    validation:
      gt_eq<>: [0.0]
  diagnostics_period_s:
    type: double
    default_value: 1.0
    unit: s
    read_only: true
    description: period of /diagnostics
    validation:
      gt<>: [0.0]
  loop:
    cpu:
      type: int
      default_value: -1
      read_only: true
      description: "pin the marker loop's thread to this CPU (-1: no pinning; a CPU the machine lacks: warned,
        unpinned)"
      validation:
        gt_eq<>: [-1]
    realtime_priority:
      type: int
      default_value: 0
      read_only: true
      description: "SCHED_FIFO priority of the marker loop's thread (0: normal; 99 is Linux's highest; where not
        permitted: warned, normal)"
      validation:
        bounds<>: [0, 99]
  inputs:
    max_clock_offset_s:
      type: double
      default_value: 0.1
      unit: s
      read_only: true
      description: "wall clock (use_sim_time false): how far the camera's or the robot's clock may be off this
        node's; a stamp further ahead of its arrival is refused as future_stamp, one further behind as
        stale_stamp"
      validation:
        gt<>: [0.0]
    clock_offset:
      type: string
      default_value: measured
      read_only: true
      description: "wall clock: how a stamp becomes a capture time in this node's clock, for the filter's latency
        compensation: measured (the stamp less the sender's clock offset, measured per topic from arrival times)
        or zero (the clocks are synchronised: the stamp is the capture time)"
      validation:
        one_of<>: [[measured, zero]]
    marker_latency_s:
      type: double
      default_value: 0.0
      unit: s
      read_only: true
      description: "the camera's least capture-to-arrival latency, which arrival times cannot tell from a clock
        offset (0: a marker counts as captured when the fastest arrive)"
      only_when: {inputs.clock_offset: measured}
      validation:
        gt_eq<>: [0.0]
      constraints: below inputs.max_clock_offset_s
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
