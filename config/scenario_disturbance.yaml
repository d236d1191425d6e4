# SPDX-License-Identifier: BSD-3-Clause
# Section V of the paper: the arm on a 3-DoF base, linear stiffness 2.26e3 N/m on every axis,
# at rest at its task pose; from t = 5 s the force of eq. (26), d_z(t) = 10 N sin(sqrt(2260/m) t),
# acts along z on the end-effector (world z: the paper's "z-direction of the end-effector").
# Gains: Table I.  ROS parameter file: `/**` applies to every node; one section per node.
/**:
  ros__parameters:
    model_file: miro_flexbase_3d.xml
    stiffness:
      type: linear
      k_n_per_m: 2260.0
    task:
      q_desired_rad: [0.0, 0.6, 0.0, 1.6, 0.0, 0.9, 0.0]
sim_bridge:
  ros__parameters:
    scenario: disturbance
    initial:
      q_m_rad: [0.0, 0.6, 0.0, 1.6, 0.0, 0.9, 0.0]
      base_offset_m: [0.0, 0.0, 0.0]
    disturbance:
      start_s: 5.0
      amplitude_n: 10.0
      direction: [0.0, 0.0, 1.0]
      # omega_rad_s defaults to sqrt(2260 / m) with m the total mass, as in eq. (26)
    camera:
      rate_hz: 1000.0
      noise_std_m: 0.0005
      latency_s: 0.001
      seed: 1
estimator:
  ros__parameters:
    kind: model
controller:
  ros__parameters:
    rate_hz: 3000.0
    enable:
      mode: always
experiment:                         # read by flexbase-experiment only (no node has this name)
  ros__parameters:
    gains: gains_table1.yaml
    duration_s: 20.0
