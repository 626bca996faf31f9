"""Core geometry of ellipses, cameras and ellipsoids, scene I/O and the GTSAM backend."""
from .camera import Camera, look_at
from .ellipse import Ellipse
from .ellipsoid import Ellipsoid
from .errors import GeometryError, InputError

__all__ = ["Camera", "Ellipse", "Ellipsoid", "GeometryError", "InputError", "look_at"]
