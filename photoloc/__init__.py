"""photoloc: absolute 6-DoF camera pose regression trained with a 3D scene geometry-aware constraint.

Conventions used everywhere in the package:
- poses are camera-to-world 4x4 rigid transforms, metres;
- quaternions are unit, w-first (w, x, y, z), in the hemisphere w >= 0 where a canonical form is needed;
- pixel (u, v) = (column, row), the centre of the top-left pixel is (0, 0);
- depth is z in the camera frame (not ray length), metres in tensors, 0 = invalid.
"""

from photoloc.errors import ConfigError, DataError, PhotolocError

__version__ = "0.1.0"
__all__ = ["PhotolocError", "DataError", "ConfigError", "__version__"]
