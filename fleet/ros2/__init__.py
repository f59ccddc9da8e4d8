"""ROS 2 vocabulary: rmw_zenoh key expressions, liveliness tokens, attachments and QoS
strings (:mod:`fleet.ros2.rmw`), and the ROS message types, CDR and RIHS01 type hashes
through rosbags (:mod:`fleet.ros2.types`).

Pure: no Zenoh, no files. Needs the ``[ros2]`` extra (rosbags, xxhash).
"""
