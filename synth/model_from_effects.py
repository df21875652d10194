"""An effects file as a model correction for ``basecal run --model FILE``.

The effects file is the one ``basecal diagnose`` writes and ``basecal
generate --effects FILE`` reads (``{"effects": [{"effect": NAME, "params":
{...}}]}``; a ``truth.json`` reads as one). Each effect acts on the
dataset's nominal model through its **own stage hooks** (:mod:`synth.effects`:
``camera``, ``target_radius``, ``encoder_bias``, ``robot_rows``): the same
physics the generator renders and the diagnosis's simulator predicts, so a
fitted effect means the same thing in all three. The result is a
:class:`pipeline.model.ModelCorrection` (pure data) that
:func:`pipeline.run.run_pipeline` applies.

What each effect corrects (``docs/effects.md`` gives the models):

* ``radial_distortion``, ``decentred_lens``: ``camera.dist``;
* ``flat_port_refraction``: the port (``camera.port``), with the air camera
  behind it: ``K`` and ``T_base_camera`` from the manifest's in-water
  paraxial pinhole (``cameras.refraction.air_camera_from_paraxial``);
* ``camera_tilt``, ``camera_misalignment``: ``T_base_camera``;
* ``focal_error``, ``sensor_skew``: ``K``;
* ``target_radius_error``: the target radius;
* ``encoder_offset``: every joint reading, less its zero offset;
* ``link_length_error``: the DH rows (a DH robot only).

Image-formation effects (``vignetting``, ``turbidity``, ``defocus_blur``)
change no estimation parameter: basecal's extraction measures each blob's
centroid and partial-coverage area as imaged and has no parameter for them;
they are listed as not applicable, with the reason.
"""

from __future__ import annotations

import os

import numpy as np

from cameras.distortion import is_ideal
from cameras.refraction import CameraPort
from pipeline.io.dataset import Dataset
from pipeline.model import ModelCorrection
from pipeline.robot import robot_from_dataset
from synth.effects import Effect, EffectError, TrueCamera, load_effects_file

__all__ = ["model_from_effects", "load_model", "NOT_APPLICABLE"]

#: Why an image-formation effect does not change estimation.
NOT_APPLICABLE = {
    "vignetting": "brightness fall-off changes the blob's brightness, not its outline; the extraction thresholds "
                  "each blob against its own background and has no vignetting parameter",
    "turbidity": "attenuation, veiling light and forward scatter change contrast and edge width, not the geometry; "
                 "the extraction has no turbidity parameter",
    "defocus_blur": "blur widens the edge but keeps the centroid and the partial-coverage area; the extraction "
                    "has no blur parameter",
}


def _entry(e: Effect) -> dict:
    return {**e.to_json(), "stage": e.stage}


def model_from_effects(ds: Dataset, effects, *, source: str = "") -> ModelCorrection:
    """The correction that a sequence of effects makes to a dataset's nominal model.

    Parameters
    ----------
    ds : pipeline.io.dataset.Dataset
        Its manifest is the nominal model the effects act on.
    effects : sequence of synth.effects.Effect
        Applied in order, each through its stage hooks.
    source : str
        Where they came from (for ``result.json`` and error messages).

    Returns
    -------
    pipeline.model.ModelCorrection
        Only what the effects changed is set.

    Raises
    ------
    synth.effects.EffectError
        An effect that cannot act on this rig (a second port, DH lengths on a
        URDF robot), one line naming ``source`` and the effect.
    """
    where = f"{source}: " if source else ""
    cam0 = ds.camera
    port0 = cam0.port
    dist0 = np.zeros(5) if is_ideal(cam0.dist) else np.asarray(cam0.dist, float)
    cam = TrueCamera(K=np.asarray(cam0.K, float), dist=dist0, T_base_camera=np.asarray(cam0.T_base_camera, float),
                     port=None if port0 is None else port0.flat)
    robot = robot_from_dataset(ds)
    bias = np.zeros(robot.n_joints)
    rows0 = None if ds.robot.dh is None else [{"a": float(r["a"]), "alpha": float(r["alpha"]), "d": float(r["d"]),
                                                 "offset": float(r.get("offset", 0.0))} for r in ds.robot.dh]
    rows = rows0
    radius = float(ds.target.radius)
    applied, not_applicable = [], []
    for e in effects:
        if e.stage == "image":
            not_applicable.append((e.name, NOT_APPLICABLE.get(e.name, "an image-formation effect: the extraction "
                                                              "has no parameter for it")))
            continue
        try:
            cam = e.camera(cam)
        except EffectError as exc:
            raise EffectError(f"{where}{exc}") from None
        radius = e.target_radius(radius)
        bias = bias + e.encoder_bias(len(bias))
        if type(e).robot_rows is not Effect.robot_rows:
            if rows is None:
                raise EffectError(f"{where}{e.name} corrects DH lengths, but this dataset's robot is a URDF "
                                  f"({ds.robot.urdf}); it has no DH rows to correct")
            rows = e.robot_rows(rows)
        applied.append(_entry(e))
    port = None
    if cam.port is not None and (port0 is None or cam.port != port0.flat):
        port = CameraPort(cam.port, port0.normal if port0 is not None else (0.0, 0.0))
    return ModelCorrection(
        K=None if np.array_equal(cam.K, cam0.K) else cam.K,
        dist=None if np.array_equal(cam.dist, dist0) else cam.dist,
        port=port,
        T_base_camera=None if np.array_equal(cam.T_base_camera, cam0.T_base_camera) else cam.T_base_camera,
        target_radius=None if radius == float(ds.target.radius) else radius,
        encoder_bias=None if not np.any(bias) else bias,
        dh=None if rows == rows0 else tuple(rows),
        source=source,
        effects=tuple(applied),
        not_applicable=tuple(not_applicable),
    )


def load_model(path: str | os.PathLike, ds: Dataset) -> ModelCorrection:
    """:func:`model_from_effects` of an effects file (``basecal run --model FILE``).

    Raises
    ------
    synth.effects.EffectError
        One line naming the file and the key at fault.
    """
    return model_from_effects(ds, load_effects_file(path), source=str(path))
