"""Reading and writing: images (TIFF stacks, folders of slices, .npy, .raw), tables, atomic files.

Everything here validates what it reads and names the file in every error; everything it writes goes
to a temporary name first and is renamed into place, so no output is ever left half-written.
"""

from .atomic import atomic_path, write_csv, write_json, write_text
from .images import Image, check_image, check_spacing, read_image, write_tiff

__all__ = [
    "Image",
    "atomic_path",
    "check_image",
    "check_spacing",
    "read_image",
    "write_csv",
    "write_json",
    "write_text",
    "write_tiff",
]
