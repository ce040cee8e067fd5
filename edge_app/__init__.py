"""DoubleTake on the edge: the runtime package (never imports torch).

Kept import-light: submodules pull in numpy/opencv/open3d only when used.
"""
__version__ = "0.1.0"
