"""semslam: real-time dense semantic RGB-D SLAM (ORB-SLAM3 tracking, neural implicit mapping)."""

__version__ = "0.1.0"
