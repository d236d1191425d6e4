# SPDX-License-Identifier: BSD-3-Clause
# Section VI of the paper: the arm on a vertical linear guide, the base released from 7.5 cm
# below its rest point; the law under test is enabled when the base passes -7.0 cm on its way up,
# until then CI holds the arm's pose.  Camera at 1 kHz, torque interface at 3 kHz.  Gains: Table II.
# ROS parameter file: `/**` applies to every node; one section per node.
/**:
  ros__parameters:
    model_file: miro_linear_guide.xml
    stiffness:                      # "2.26e3 N/m near the operating point", preloaded by gravity
      type: linear
      k_n_per_m: 2260.0
    task:
      q_desired_rad: [0.0, 0.6, 0.0, 1.6, 0.0, 0.9, 0.0]   # the arm's task pose (assumption: not in the paper)
sim_bridge:
  ros__parameters:
    scenario: release
    # Friction of the guide: not given in the paper.  Identified once with `flexbase-reproduce
    # identify-friction --write-config` (flexbase_control/study/reproduce.py).  One number cannot fix two
    # parameters, so the stiction is fixed at 3 N: its stick zone F/k = 1.33 mm lies inside the 2 %
    # settling band of 1.5 mm, so where the base sticks (and MuJoCo's soft frictionloss creep) does
    # not decide the settling time.  The viscous friction was searched over [0, 120] N s/m (grid, then
    # bisection to 0.5 N s/m) for the smallest value at which CI's release settling time (2 % band of
    # the initial deflection, from the release, true state, Table II gains, 8 s runs) meets the
    # paper's 2.5 s: 2.500 s at 31.30 N s/m (2.501 s at 31.11 N s/m).  Sensitivity and alternatives:
    # docs/results.md.  The other laws' settling times are predictions, not fits.
    guide_viscous_ns_per_m: 31.30
    guide_stiction_n: 3.0
    initial:
      q_m_rad: [0.0, 0.6, 0.0, 1.6, 0.0, 0.9, 0.0]
      base_offset_m: [-0.075]       # held 7.5 cm below the rest point by the rope ...
    release:
      time_s: 0.5                   # ... until the rope is cut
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
      mode: base_above              # enable the law under test when b - b_d rises above -7.0 cm
      axis: 0
      threshold_m: -0.07
experiment:                         # read by flexbase-experiment only (no node has this name)
  ros__parameters:
    gains: gains_table2.yaml
    duration_s: 6.0
