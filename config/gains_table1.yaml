# SPDX-License-Identifier: BSD-3-Clause
# Control gains of Table I of the paper (simulation, Section V), in SI units.
# The paper's unit labels have typos: D_r is N s/m, D_n (its D_v, the null-space damping)
# is N m s/rad and K_p maps momentum to metres, s/kg (docs/design.md, "What the package decides where the paper is silent").
# Use with: --ros-args --params-file gains_table1.yaml  (the law is chosen by `law`).
controller:
  ros__parameters:
    law: pa                        # ci | ivd | lvd | pa
    task:                          # K_x = diag(K_pos I3, K_orient I3, K_elbow), the same for every law
      k_pos_n_per_m: 600.0
      k_orient_nm_per_rad: 24.0
      k_elbow_nm_per_rad: 18.0
    impedance:                     # D_x of CI (23), also the impedance part of IVD (24)
      d_pos_ns_per_m: 100.0
      d_orient_nms_per_rad: 5.0
      d_elbow_nms_per_rad: 0.5
    ivd:
      d_b_ns_per_m: 25.0           # D_b of (24)
    lvd:                           # (25a-c)
      kb_n_per_m: 8000.0
      kr_n_per_m: 2000.0
      dr_ns_per_m: 542.54
      dn_nms_per_rad: 25.0
    pa:                            # (13), (14), (16)
      kr_n_per_m: 10000.0
      dr_ns_per_m: 1100.0
      dn_nms_per_rad: 25.0
      kp_s_per_kg: 0.008
