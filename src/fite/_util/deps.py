"""Late, clear imports of heavy or optional packages."""

from __future__ import annotations

import importlib
from types import ModuleType

from fite.errors import MissingDependencyError

_PIP_NAMES = {"igl": "libigl", "PIL": "pillow", "skimage": "scikit-image", "yaml": "pyyaml"}


def require(module: str, *, feature: str) -> ModuleType:
    """Import ``module`` or raise MissingDependencyError naming the feature and the pip command."""
    try:
        return importlib.import_module(module)
    except ImportError as e:
        pip = _PIP_NAMES.get(module.split(".")[0], module.split(".")[0])
        raise MissingDependencyError(
            f"{feature} needs the package {pip!r}, which failed to import ({e}); "
            f"install it with: pip install {pip}"
        ) from e
