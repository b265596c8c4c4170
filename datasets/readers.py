"""Imports every reader and generator so that they register themselves."""

from . import (  # noqa: F401
    replica,
    rosbag,
    scan_folder,
    semantickitti,
    sevenscenes,
    synthetic_drive,
    synthetic_leaves,
    synthetic_paper,
    synthetic_room,
    synthetic_street,
    tum,
)

# isort: split
# last: it claims only folders that hold nothing but images, after every other layout had its turn
from . import image_folder  # noqa: F401
