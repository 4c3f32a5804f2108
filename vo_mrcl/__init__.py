"""vo_mrcl: multi-robot cooperative localization from visible light positioning and odometry."""

__version__ = "0.1.0"
