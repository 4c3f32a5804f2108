"""Converters of recordings made elsewhere into vo_mrcl logs (``vo-mrcl convert ...``).

``bag``: ROS 1 bags and rosbag2 folders; ``mrclam``: the UTIAS MRCLAM Dataset 6 text files.
"""
