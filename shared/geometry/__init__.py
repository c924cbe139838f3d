"""Geometry both sides agree on: SE(3) poses, pinhole cameras and BEV grids."""

from shared.geometry.bev import BevGrid
from shared.geometry.camera import PinholeCamera
from shared.geometry.pose import Pose

__all__ = ["BevGrid", "PinholeCamera", "Pose"]
