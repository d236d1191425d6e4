# SPDX-License-Identifier: BSD-3-Clause
# PA gains tuned for the release scenario by flexbase-tune (trial 53 of 100, worst of the nominal plant and 4 variants per trial):
#   flexbase-tune --law pa --scenario release --trials 100 --duration 6 --jobs 2 --objectives settling,rms --variants 4 --config out/final/robust-lvd/gains.yaml --out out/final/robust-pa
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
      kb_n_per_m: 4120.1
      kr_n_per_m: 2099.0
      dr_ns_per_m: 539.34
      dn_nms_per_rad: 5.0942
    pa:
      kr_n_per_m: 9617.3
      dr_ns_per_m: 828.13
      dn_nms_per_rad: 8.6164
      kp_s_per_kg: 0.002323
tune:
  ros__parameters:
    lvd:
      command: flexbase-tune --law lvd --scenario release --trials 100 --duration 6 --jobs 2 --objectives settling,rms
        --variants 4 --out out/final/robust-lvd
      trials: 100
      variants: 4
      duration_s: 6.0
      state_source: truth
      nominal_settling_s: 1.0623
      wall_s: 987.1
      executor: 2 local processes (fork)
      cpu: Intel(R) Xeon(R) Processor
    pa:
      command: flexbase-tune --law pa --scenario release --trials 100 --duration 6 --jobs 2 --objectives settling,rms
        --variants 4 --config out/final/robust-lvd/gains.yaml --out out/final/robust-pa
      trials: 100
      variants: 4
      duration_s: 6.0
      state_source: truth
      nominal_settling_s: 1.3442
      wall_s: 540.4
      executor: 2 local processes (fork)
      cpu: Intel(R) Xeon(R) Processor
