# SPDX-License-Identifier: BSD-3-Clause
# Control gains of Table II of the paper (experiment, Section VI), in SI units.
# K_x is the one of Table I (the paper: "the task-space stiffness K_x was selected to be
# the same for all approaches (see Table I)").  Unit typos as noted in gains_table1.yaml.
controller:
  ros__parameters:
    law: pa                        # ci | ivd | lvd | pa
    task:
      k_pos_n_per_m: 600.0
      k_orient_nm_per_rad: 24.0
      k_elbow_nm_per_rad: 18.0
    impedance:
      d_pos_ns_per_m: 10.0
      d_orient_nms_per_rad: 0.5
      d_elbow_nms_per_rad: 0.05
    ivd:
      d_b_ns_per_m: 25.0
    lvd:
      kb_n_per_m: 720.0
      kr_n_per_m: 2000.0
      dr_ns_per_m: 542.54
      dn_nms_per_rad: 2.5
    pa:
      kr_n_per_m: 10000.0
      dr_ns_per_m: 1100.0
      dn_nms_per_rad: 2.5
      kp_s_per_kg: 0.0008
