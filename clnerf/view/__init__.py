"""The browser viewer: ``clnerf view RUN`` and ``clnerf train --view``.

A page served by viser (the library nerfstudio's viewer is built on) on
which the mouse orbits, pans and zooms; the frames are clnerf's own renders
of the field (:mod:`clnerf.view.viewer`), the cameras of the page and of the
run are converted in :mod:`clnerf.view.cameras`, and frames are rendered a
batch of rays at a time within a time budget (:mod:`clnerf.view.frames`).
viser is an optional dependency: the ``view`` extra.
"""

from __future__ import annotations

from ..errors import UsageError

VIEW_EXTRA = "pip install 'clnerf[view]' (in a checkout: source tools/venv.sh view)"


def require_viser():
    """The viser module; a UsageError saying what to install when it is missing."""
    try:
        import viser
    except ImportError as exc:
        raise UsageError(f"the viewer needs viser, which is not installed ({exc.msg}): "
                         f"{VIEW_EXTRA}") from None
    return viser
