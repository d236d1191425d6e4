# SPDX-License-Identifier: BSD-3-Clause
# PA gains tuned for the release scenario by flexbase-tune (trial 28 of 60, worst of the nominal plant and 2 variants per trial):
#   flexbase-tune --law pa --scenario release --trials 60 --duration 6 --jobs 2 --variants 2 --config out/tune/robust-lvd/gains.yaml --out out/tune/robust-pa
# The other gains are those of the scenario and its --config files. Load it as it is:
#   controller --ros-args --params-file gains.yaml ...
controller:
  ros__parameters:
    law: pa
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
      kb_n_per_m: 812.73
      kr_n_per_m: 1578.6
      dr_ns_per_m: 282.44
      dn_nms_per_rad: 5.3475
    pa:
      kr_n_per_m: 3663.8
      dr_ns_per_m: 782.28
      dn_nms_per_rad: 0.8311
      kp_s_per_kg: 0.0030672
tune:
  ros__parameters:
    lvd:
      command: flexbase-tune --law lvd --scenario release --trials 28 --duration 6 --jobs 2 --variants 4 --out out/tune/robust-lvd
      trials: 28
      variants: 4
      duration_s: 6.0
      state_source: truth
      nominal_settling_s: 1.6226
      wall_s: 158.0
      executor: 2 local processes (fork)
      cpu: Intel(R) Xeon(R) Processor
    pa:
      command: flexbase-tune --law pa --scenario release --trials 60 --duration 6 --jobs 2 --variants 2 --config
        out/tune/robust-lvd/gains.yaml --out out/tune/robust-pa
      trials: 60
      variants: 2
      duration_s: 6.0
      state_source: truth
      nominal_settling_s: 1.0247
      wall_s: 192.4
      executor: 2 local processes (fork)
      cpu: Intel(R) Xeon(R) Processor
