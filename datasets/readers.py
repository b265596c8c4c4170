"""Imports every reader and generator so that they register themselves."""

from . import (  # noqa: F401
    replica,
    rosbag,
    scan_folder,
    semantickitti,
    sevenscenes,
    synthetic_paper,
    synthetic_room,
    synthetic_street,
    tum,
)
