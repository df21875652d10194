"""basecal's defaults, in one place: the default rig (camera, calibration grid,
displacement, tool orientation, target) and the nominal noise figures.

The generator, the Monte-Carlo sweeps, the CLI and ``basecal run`` (for a
manifest without ``noise``) all read them from here.

Everything is expressed in the conventions of ``docs/conventions.md``: mm,
rad, ``T_a_b`` maps frame b into frame a. The defaults are chosen so that the
Zebra-Zero-like arm (``pipeline.robot.kinematics.zebra_zero_like``) reaches every
grid point from both the planned and the actual base with the target facing
the camera, and the camera sees the target at every point from both bases.
"""

from __future__ import annotations

import numpy as np

from cameras.transforms import make_T

__all__ = [
    "DEFAULT_IMAGE_SIZE",
    "DEFAULT_K",
    "DEFAULT_T_BASE_CAMERA",
    "DEFAULT_T_PLANNED_ACTUAL",
    "DEFAULT_R_PLANNED_TOOL",
    "DEFAULT_TARGET_RADIUS",
    "PIXEL_STD",
    "JOINT_STD",
    "IMAGE_NOISE_STD",
    "AREA_STD_REL",
    "default_grid",
]

#: Centroid one-sigma, px: the generator's default, and what ``basecal run``
#: assumes when the manifest has no ``noise.pixel_std`` (with a warning).
PIXEL_STD = 0.3

#: Encoder one-sigma, rad: the generator's default, and what ``basecal run``
#: assumes when the manifest has no ``noise.joint_std`` (with a warning).
JOINT_STD = 2.0e-4

#: Sensor noise of rendered images, one-sigma in units of full scale.
IMAGE_NOISE_STD = 0.01

#: Relative one-sigma of a blob's area in the Monte-Carlo rig (the floor of
#: :func:`pipeline.vision.points.default_area_std`).
AREA_STD_REL = 0.005

#: Image size ``(width, height)``, px.
DEFAULT_IMAGE_SIZE = (640, 480)

#: OpenCV camera matrix, px (principal point at the image centre, OpenCV convention).
DEFAULT_K = np.array([[800.0, 0.0, 319.5], [0.0, 800.0, 239.5], [0.0, 0.0, 1.0]])

#: Camera on a mast fixed to the base, 900 mm up, looking straight down
#: (camera z = -base z, camera x = base x, camera y = -base y), above the grid.
DEFAULT_T_BASE_CAMERA = make_T(np.diag([1.0, -1.0, -1.0]), [270.0, 0.0, 900.0])

#: The paper's experiment (section 6.1): translation (-10, -60, 0) mm, yaw pi/9:
#: ``make_T(euler_zyx_to_R([pi / 9, 0, 0]), [-10, -60, 0])`` written out to the bit, so
#: that importing basecal does not import scipy's rotations (a tenth of a second);
#: tests/test_startup.py checks that the two agree.
DEFAULT_T_PLANNED_ACTUAL = np.array([[0.9396926207859083, -0.34202014332566866, 0.0, -10.0],
                                     [0.34202014332566866, 0.9396926207859083, 0.0, -60.0],
                                     [0.0, 0.0, 0.9999999999999999, 0.0],
                                     [0.0, 0.0, 0.0, 1.0]])

#: Tool orientation at every grid point, in the planned (world) frame: tool z
#: points up, towards the camera, so the target (sphere or disc) faces it.
DEFAULT_R_PLANNED_TOOL = np.eye(3)

#: Target sphere radius, mm.
DEFAULT_TARGET_RADIUS = 12.0


def default_grid(n_points: int = 18) -> np.ndarray:
    """Calibration grid points in the planned frame.

    The 18-point default (the paper's simulation size) is a 3 x 3 x 2 grid:
    x in {200, 270, 340}, y in {-80, 0, 80}, z in {100, 180} mm. Other sizes
    fill a box of the same extent with a near-cubic lattice and keep the first
    ``n_points`` of it, ordered layer by layer.

    Parameters
    ----------
    n_points : int
        Number of grid points, >= 3.

    Returns
    -------
    p_planned : (n_points, 3) float, mm
    """
    if n_points < 3:
        raise ValueError(f"a calibration grid needs at least 3 points, got {n_points}")
    lo = np.array([200.0, -80.0, 100.0])
    hi = np.array([340.0, 80.0, 180.0])
    if n_points == 18:
        shape = (3, 3, 2)
    else:
        # smallest lattice nx*ny*nz >= n with nz <= nx, ny and roughly cubic in x, y
        nz = 2 if n_points >= 8 else 1
        per_layer = int(np.ceil(n_points / nz))
        nx = int(np.ceil(np.sqrt(per_layer)))
        ny = int(np.ceil(per_layer / nx))
        shape = (nx, ny, nz)
    axes = [np.linspace(lo[i], hi[i], shape[i]) if shape[i] > 1 else np.array([(lo[i] + hi[i]) / 2]) for i in range(3)]
    zz, yy, xx = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    p = np.stack([xx.ravel(), yy.ravel(), zz.ravel()], axis=1)
    return p[:n_points].copy()
