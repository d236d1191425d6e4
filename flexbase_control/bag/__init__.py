# SPDX-License-Identifier: BSD-3-Clause
"""rosbag2 bags of the contract topics: writing, reading, live recording and recovery."""

from flexbase_control.bag.messages import BagError, jazzy_typestore
from flexbase_control.bag.reader import (
    DDS_LOST_KEY,
    TopicData,
    bag_custom_data,
    read_bag,
    recorder_losses,
    update_custom_data,
)
from flexbase_control.bag.writer import BAG_VERSION, HIGH_RATE_QOS, BagWriter, qos_profile

__all__ = ["BAG_VERSION", "DDS_LOST_KEY", "HIGH_RATE_QOS", "BagError", "BagWriter", "TopicData", "bag_custom_data",
           "jazzy_typestore", "qos_profile", "read_bag", "recorder_losses", "update_custom_data"]
