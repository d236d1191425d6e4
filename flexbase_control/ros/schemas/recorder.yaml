# SPDX-License-Identifier: BSD-3-Clause
# The recorder node's parameters (flexbase_control/ros/recorder.py), in the format of
# generate_parameter_library with the additions described in flexbase_control/ros/schema.py.
recorder:
  output_dir:
    type: string
    default_value: ""
    read_only: true
    description: "bag directory to create (empty: ./flexbase_<UTC time>)"
    constraints: must not exist; its parent must be a writable directory
  topics:
    type: string_array
    default_value: [/joint_states, /effort_controller/commands, /base_marker/pose, /flexbase/base_state,
                    /flexbase/momentum, /flexbase/sim/base_truth, /diagnostics]
    read_only: true
    description: "topics to record (default: the contract topics and /diagnostics)"
    validation:
      not_empty<>: []
      unique<>: []
    constraints: valid topic names, none twice once resolved
  reliable_topics:
    type: string_array
    default_value: [/diagnostics]
    read_only: true
    description: "topics subscribed with reliable QoS (others: best effort)"
    validation:
      unique<>: []
    constraints: valid topic names
  queue_depth:
    type: int
    default_value: 2000
    unit: messages
    read_only: true
    description: reader history per topic (keep last)
    validation:
      bounds<>: [1, 1000000]
  flush_interval_s:
    type: double
    default_value: 0.5
    unit: s
    read_only: true
    description: interval at which the MCAP chunk is completed and handed to the OS; bounds what a SIGKILL loses
    validation:
      gt<>: [0.0]
      lt_eq<>: [3600.0]
  min_free_space_mb:
    type: int
    default_value: 100
    unit: MB
    read_only: true
    description: refuse to start, and stop recording, below this free space
    validation:
      gt_eq<>: [0]
    constraints: free on the file system of output_dir at start
  match_wait_s:
    type: double
    default_value: 0.0
    unit: s
    read_only: true
    description: "at activate, wait at most this long (wall time) until every topic has a matched publisher, so
      that a run started next is recorded from its first message (the experiments set it; 0: do not wait)"
    validation:
      bounds<>: [0.0, 600.0]
  stop_drain_s:
    type: double
    default_value: 0.2
    unit: s
    read_only: true
    description: "after SIGINT/SIGTERM, keep writing received messages at most this long (0: close at once)"
    validation:
      bounds<>: [0.0, 60.0]
  custom_data:
    type: string_array
    read_only: true
    description: key=value entries for metadata.yaml's custom_data
    constraints: each key=value with a key, no key twice, not the recorder's own dds_lost key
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
