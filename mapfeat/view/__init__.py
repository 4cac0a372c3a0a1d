"""``mapfeat view``: offline HTML pages to look at drives (see ``docs/view.md``).

:func:`write_view` writes a store index and one self-contained page per drive: the map
(graph edges around the drive, GPS fixes coloured by ``prob``, unmatched fixes, segment
breaks, the matched route), a time cursor that moves the car along the route, linked
time panels of the 15 features and CAN, and the camera frame nearest the cursor.
"""

from __future__ import annotations

from mapfeat.view.config import ViewConfig
from mapfeat.view.data import DriveData, load_drive, store_summary
from mapfeat.view.page import ViewResult, drive_page, index_page, write_view

__all__ = [
    "ViewConfig",
    "ViewResult",
    "DriveData",
    "write_view",
    "load_drive",
    "store_summary",
    "drive_page",
    "index_page",
]
