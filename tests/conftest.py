"""Shared fixtures: rendering is skipped where no headless EGL exists."""

import os

import pytest

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


def _egl() -> bool:
    from synth.render import egl_available

    return egl_available()


_EGL = None


def egl_ok() -> bool:
    global _EGL
    if _EGL is None:
        _EGL = _egl()
    return _EGL


def pytest_collection_modifyitems(config, items):
    if any(item.get_closest_marker("render") for item in items) and not egl_ok():
        skip = pytest.mark.skip(reason="no headless EGL here (pyrender cannot render)")
        for item in items:
            if item.get_closest_marker("render"):
                item.add_marker(skip)
