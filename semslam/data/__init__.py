"""Datasets: the frame type, loaders for each on-disk format, and the embedded synthetic scene."""

from semslam.data.base import FrameSequence
from semslam.data.frame import RGBDFrame
from semslam.data.registry import data_root, get_loader, known_formats, open_dataset, register_format

__all__ = ["FrameSequence", "RGBDFrame", "data_root", "get_loader", "known_formats", "open_dataset", "register_format"]
