# SPDX-License-Identifier: BSD-3-Clause
# The `experiment` section of the scenario files: read by flexbase-experiment, flexbase-sweep and
# flexbase-reproduce (flexbase_control/study/experiment.py), never by a node. Same format as the
# nodes' schemas (flexbase_control/ros/schema.py); the parameter files are checked against it
# before anything runs (flexbase_control/study/config.py).
experiment:
  gains:
    type: string
    default_value: gains_table1.yaml
    read_only: true
    description: the gains file of the scenario (a file of config/ or a path), read before the scenario's own
    validation:
      not_empty<>: []
  duration_s:
    type: double
    default_value: 10.0
    unit: s
    dynamic_typing: true
    read_only: true
    description: simulated time of a run unless --duration is given
    validation:
      gt<>: [0.0]
  allow_unknown_parameters:
    type: bool
    default_value: false
    read_only: true
    description: "unknown parameters and sections of the files are warned of instead of refused"
