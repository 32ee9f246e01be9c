"""craniodrill: autonomous cranial-window drilling as a Drake diagram.

Import order matters: pydrake (and cv2) must be loaded before torch, as Drake documents
a crash otherwise. Importing this package does that once, so every entry point that goes
through ``craniodrill`` is safe.
"""

import cv2  # noqa: F401  (before torch, see above)
import pydrake.common  # noqa: F401  (before torch, see above)

__version__ = "0.1.0"
