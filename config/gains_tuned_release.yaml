# SPDX-License-Identifier: BSD-3-Clause
# PA gains tuned for the release scenario by flexbase-tune (trial 28 of 100):
#   flexbase-tune --law pa --scenario release --trials 100 --duration 6 --jobs 2 --objectives settling,rms --seed 1 --config out/final/nominal-lvd/gains.yaml --out out/final/nominal-pa-seed1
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
      kb_n_per_m: 1086.4
      kr_n_per_m: 549.78
      dr_ns_per_m: 143.22
      dn_nms_per_rad: 4.8388
    pa:
      kr_n_per_m: 3149.4
      dr_ns_per_m: 441.19
      dn_nms_per_rad: 4.4754
      kp_s_per_kg: 0.0055746
tune:
  ros__parameters:
    lvd:
      command: flexbase-tune --law lvd --scenario release --trials 100 --duration 6 --jobs 2 --objectives settling,rms
        --out out/final/nominal-lvd
      trials: 100
      variants: 0
      duration_s: 6.0
      state_source: truth
      nominal_settling_s: 0.9712
      wall_s: 164.9
      executor: 2 local processes (fork)
      cpu: Intel(R) Xeon(R) Processor
    pa:
      command: flexbase-tune --law pa --scenario release --trials 100 --duration 6 --jobs 2 --objectives settling,rms
        --seed 1 --config out/final/nominal-lvd/gains.yaml --out out/final/nominal-pa-seed1
      trials: 100
      variants: 0
      duration_s: 6.0
      state_source: truth
      nominal_settling_s: 0.7558
      wall_s: 180.0
      executor: 2 local processes (fork)
      cpu: Intel(R) Xeon(R) Processor
