"""basecal cameras package: pure-math camera models (numpy / scipy / OpenCV, no I/O).

Submodules
----------
transforms  rigid transforms and rotation parameterisations
pinhole     ideal OpenCV pinhole and the paper's camera model (eqs 9-13)
distortion  OpenCV lens distortion (4, 5, 8, 12 or 14 coefficients)
refraction  flat-port refractive camera (pinhole in air behind glass, water outside)
silhouette  image ellipses of spheres and discs, their inverses, the area law (eq 17)
"""

from . import distortion, pinhole, refraction, silhouette, transforms
from .distortion import *  # noqa: F401,F403
from .pinhole import *  # noqa: F401,F403
from .refraction import *  # noqa: F401,F403
from .silhouette import *  # noqa: F401,F403
from .transforms import *  # noqa: F401,F403

__all__ = (
    ["transforms", "pinhole", "distortion", "refraction", "silhouette"]
    + list(transforms.__all__)
    + list(pinhole.__all__)
    + list(distortion.__all__)
    + list(refraction.__all__)
    + list(silhouette.__all__)
)
