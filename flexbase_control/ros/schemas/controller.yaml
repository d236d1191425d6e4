# SPDX-License-Identifier: BSD-3-Clause
# The controller node's parameters (flexbase_control/ros/controller.py), in the format of
# generate_parameter_library with the additions described in flexbase_control/ros/schema.py.
# The node declares and validates exactly these; docs/nodes.md's table is written from this file.
# The gains mirror flexbase_control/core/laws/params.py (GAINS), which the core validates with
# itself offline; test/test_schemas.py checks that the two agree.
controller:
  law:
    type: string
    default_value: pa
    read_only: false
    description: control law under test
    validation:
      one_of<>: [[ci, ivd, lvd, pa]]
  rate_hz:
    type: double
    default_value: 3000.0
    unit: Hz
    read_only: true
    description: control rate
    validation:
      gt<>: [0.0]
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
      description: "the base spring the laws assume (cubic: grad psi = k (b + c b^3))"
      validation:
        one_of<>: [[linear, cubic]]
    k_n_per_m:
      type: double
      default_value: 2260.0
      unit: N/m
      read_only: true
      description: spring stiffness k
      validation:
        gt<>: [0.0]
      constraints: the spring carries the robot (a rest point within 0.5 m)
    c_per_m2:
      type: double
      default_value: 0.0
      unit: 1/m^2
      read_only: true
      description: cubic hardening c
      only_when: {stiffness.type: cubic}
      validation:
        gt_eq<>: [0.0]
  task:
    q_desired_rad:
      type: double_array
      default_value: [0.0, 0.6, 0.0, 1.6, 0.0, 0.9, 0.0]
      unit: rad
      read_only: true
      description: arm configuration of the task x_d
      validation:
        not_empty<>: []
      constraints: one value per arm joint of the model, within the joint limits
    desired_from:
      type: string
      default_value: parameter
      read_only: true
      description: "where x_d comes from: parameter (the pose at task.q_desired_rad) or current (the pose the arm
        stands in when the controller is activated, taken from the newest joint state)"
      validation:
        one_of<>: [[parameter, current]]
    k_pos_n_per_m:
      type: double
      default_value: 600.0
      unit: N/m
      dynamic_typing: true
      read_only: false
      description: K_x position stiffness
      validation:
        gt<>: [0.0]
    k_orient_nm_per_rad:
      type: double
      default_value: 24.0
      unit: N m/rad
      dynamic_typing: true
      read_only: false
      description: K_x orientation stiffness
      validation:
        gt<>: [0.0]
    k_elbow_nm_per_rad:
      type: double
      default_value: 18.0
      unit: N m/rad
      dynamic_typing: true
      read_only: false
      description: K_x elbow stiffness
      validation:
        gt<>: [0.0]
  impedance:
    d_pos_ns_per_m:
      type: double
      default_value: 100.0
      unit: N s/m
      dynamic_typing: true
      read_only: false
      description: D_x position damping of CI/IVD
      validation:
        gt_eq<>: [0.0]
    d_orient_nms_per_rad:
      type: double
      default_value: 5.0
      unit: N m s/rad
      dynamic_typing: true
      read_only: false
      description: D_x orientation damping of CI/IVD
      validation:
        gt_eq<>: [0.0]
    d_elbow_nms_per_rad:
      type: double
      default_value: 0.5
      unit: N m s/rad
      dynamic_typing: true
      read_only: false
      description: D_x elbow damping of CI/IVD
      validation:
        gt_eq<>: [0.0]
  ivd:
    d_b_ns_per_m:
      type: double
      default_value: 25.0
      unit: N s/m
      dynamic_typing: true
      read_only: false
      description: D_b base damping of IVD (24)
      validation:
        gt_eq<>: [0.0]
  lvd:
    kb_n_per_m:
      type: double
      default_value: 8000.0
      unit: N/m
      dynamic_typing: true
      read_only: false
      description: K_b base feedback of LVD (25b)
      validation:
        gt_eq<>: [0.0]
    kr_n_per_m:
      type: double
      default_value: 2000.0
      unit: N/m
      dynamic_typing: true
      read_only: false
      description: K_r CoM stiffness of LVD (25b)
      validation:
        gt<>: [0.0]
    dr_ns_per_m:
      type: double
      default_value: 542.54
      unit: N s/m
      dynamic_typing: true
      read_only: false
      description: D_r CoM damping of LVD (25b)
      validation:
        gt<>: [0.0]
    dn_nms_per_rad:
      type: double
      default_value: 25.0
      unit: N m s/rad
      dynamic_typing: true
      read_only: false
      description: D_v null-space damping of LVD (25c)
      validation:
        gt<>: [0.0]
  pa:
    kr_n_per_m:
      type: double
      default_value: 10000.0
      unit: N/m
      dynamic_typing: true
      read_only: false
      description: K_r CoM stiffness of PA (14)
      validation:
        gt<>: [0.0]
    dr_ns_per_m:
      type: double
      default_value: 1100.0
      unit: N s/m
      dynamic_typing: true
      read_only: false
      description: D_r CoM damping of PA (14)
      validation:
        gt<>: [0.0]
    dn_nms_per_rad:
      type: double
      default_value: 25.0
      unit: N m s/rad
      dynamic_typing: true
      read_only: false
      description: D_v null-space damping of PA (16)
      validation:
        gt<>: [0.0]
    kp_s_per_kg:
      type: double
      default_value: 0.008
      unit: s/kg
      dynamic_typing: true
      read_only: false
      description: K_p momentum-to-CoM gain of PA (13)
      validation:
        gt_eq<>: [0.0]
  enable:
    mode:
      type: string
      default_value: always
      read_only: true
      description: when the law takes over from CI (base_above / base_below a threshold on b - b_d)
      validation:
        one_of<>: [[always, base_above, base_below]]
    axis:
      type: int
      default_value: 0
      read_only: true
      description: base coordinate of the enable condition
      validation:
        gt_eq<>: [0]
      constraints: below the model's number of base axes
    threshold_m:
      type: double
      default_value: 0.0
      unit: m
      read_only: true
      description: enable threshold on b - b_d
  safety:
    effort_limit_scale:
      type: double
      default_value: 1.0
      read_only: true
      description: fraction of the model's torque limits allowed
      validation:
        gt<>: [0.0]
        lt_eq<>: [1.0]
    max_effort_rate_nm_per_s:
      type: double
      default_value: 2000.0
      unit: N m/s
      read_only: true
      description: largest torque change per second, every joint
      validation:
        gt<>: [0.0]
    joint_state_timeout_s:
      type: double
      default_value: 0.005
      unit: s
      read_only: true
      description: older joint states switch to the safe mode (gravity compensation + joint damping)
      validation:
        gt<>: [0.0]
    base_state_timeout_s:
      type: double
      default_value: 0.02
      unit: s
      read_only: true
      description: older base estimates make the laws that need them fall back to CI
      validation:
        gt<>: [0.0]
    safe_mode_damping_nms_per_rad:
      type: double
      default_value: 2.0
      unit: N m s/rad
      read_only: true
      description: "joint damping of the safe mode (0: gravity compensation alone)"
      validation:
        gt_eq<>: [0.0]
  joints:
    type: string_array
    default_value: [""]
    read_only: true
    description: 'joint order of the commands ([] or [""]: the model''s arm joint order)'
    constraints: the model's arm joints, each once
  loop:
    mode:
      type: string
      default_value: thread
      read_only: true
      description: thread (own thread, absolute deadlines), timer (rclpy timer) or triggered (one cycle per
        joint state, for the sim bridge's lockstep pacing)
      validation:
        one_of<>: [[thread, timer, triggered]]
    estimate_wait_s:
      type: double
      default_value: 0.5
      unit: s
      read_only: true
      description: "triggered: longest wait (wall time) for the base estimate a lockstep joint state names; then
        the newest at hand (counted as estimate_wait_timeouts)"
      validation:
        gt<>: [0.0]
    estimate_match_wait_s:
      type: double
      default_value: 10.0
      unit: s
      read_only: true
      description: "triggered: at activate, longest wait (wall time) until /flexbase/base_state and
        /flexbase/momentum each have a matched publisher, so that the first estimates a lockstep joint state
        names are not missed (0: do not wait)"
      validation:
        bounds<>: [0.0, 600.0]
    cpu:
      type: int
      default_value: -1
      read_only: true
      description: "pin the loop thread to this CPU (-1: no pinning; a CPU the machine lacks: warned, unpinned)"
      validation:
        gt_eq<>: [-1]
    realtime_priority:
      type: int
      default_value: 0
      read_only: true
      description: "SCHED_FIFO priority of the loop thread (0: normal; 99 is Linux's highest; where not
        permitted: warned, normal)"
      validation:
        bounds<>: [0, 99]
    cpu_dma_latency_us:
      type: int
      default_value: -1
      unit: us
      read_only: true
      description: "while active, hold Linux's CPU wake-up latency request (/dev/cpu_dma_latency) at this bound
        (0: idle CPUs poll instead of halting; -1: leave the machine's idle states alone; where not permitted:
        warned, not held). It applies to every CPU of the machine"
      validation:
        bounds<>: [-1, 2000000000]
  base_frame_id:
    type: string
    default_value: world
    read_only: true
    description: "expected frame_id of the base estimate (empty: not checked)"
  diagnostics_period_s:
    type: double
    default_value: 1.0
    unit: s
    read_only: true
    description: period of /diagnostics
    validation:
      gt<>: [0.0]
  inputs:
    max_clock_offset_s:
      type: double
      default_value: 0.1
      unit: s
      read_only: true
      description: "wall clock (use_sim_time false): how far a sender's clock may be off this node's; a stamp
        further ahead of its arrival is refused as future_stamp, one further behind as stale_stamp (input ages
        count from arrival, the stamps order the messages; under use_sim_time the stamps are the measure)"
      validation:
        gt<>: [0.0]
  autostart:
    type: bool
    default_value: true
    read_only: true
    description: "configure and activate at start (false: wait in unconfigured for the lifecycle transitions)"
  lifecycle:
    handover_s:
      type: double
      default_value: 0.1
      unit: s
      read_only: true
      description: "deactivate: how long the safe-mode torque (gravity compensation and joint damping) is
        published, reached within the rate limit, before the commands stop"
      validation:
        gt<>: [0.0]
        lt_eq<>: [10.0]
  allow_unknown_parameters:
    type: bool
    default_value: false
    read_only: true
    description: "a parameter the files give this node that it does not declare (a typo), or one in /** that no node declares, is logged as a warning instead of refused"
