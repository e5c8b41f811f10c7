"""`nerfrpn view`: a grid, its boxes and its cameras in 3D in the browser (viser).

Modules: `content` (what is shown, read and checked, in world metres: `load_content`),
`scene` (the viser scene and GUI: `show` serves it and returns the running `Viewer`),
`browser` (a page in headless Chromium over the DevTools protocol: screenshot and console),
`cli` (the command). Names below are imported lazily so that ``nerfrpn --help`` does not
pull in jax or viser.
"""

import importlib

_EXPORTS = {
    "BoxSet": "content",
    "CameraSet": "content",
    "ViewContent": "content",
    "load_content": "content",
    "ViewCamera": "scene",
    "Viewer": "scene",
    "default_camera": "scene",
    "show": "scene",
    "capture": "browser",
    "find_browser": "browser",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        module = importlib.import_module(f"nerfrpn_jax.view.{_EXPORTS[name]}")
        return getattr(module, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return __all__
