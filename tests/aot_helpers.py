"""What the tests of the ahead-of-time builds share: a module loaded from a file, not from the package."""

from __future__ import annotations

import importlib.util
from pathlib import Path


def load_file(path, name: str):
    """The module in file ``path`` (a ``.py`` or a built extension), imported as ``name``."""
    spec = importlib.util.spec_from_file_location(name, Path(path))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def built(folder, name: str):
    """The extension module ``name`` that a build wrote in ``folder`` (``_limb_aot``, ...)."""
    return load_file(next(Path(folder).glob(f"{name}*.so")), name)
