"""The observation components an experiment can choose (``[env] observation`` of the matrix).

Every component comes from the perceived / measured state, never the truth. The matrix uses
``target_body, rate_measured`` (6 floats); a :class:`~capctl.sim.spec.SimSpec` built without the
field (and runs recorded before it existed) uses the 10-vector ``q_perceived, rate_measured,
target_body``. ``docs/learning.md`` measures what the choice does to SAC's learning pace.
"""

from __future__ import annotations

__all__ = ["OBS_COMPONENTS", "obs_dim", "obs_slices"]

#: name -> (size, meaning)
OBS_COMPONENTS: dict[str, tuple[int, str]] = {
    "q_perceived": (4, "perceived attitude quaternion (w, x, y, z), w >= 0"),
    "rate_measured": (3, "measured body rate / rate_obs_scale_deg_s, body frame"),
    "target_body": (3, "unit target direction in the perceived body frame"),
}


def obs_dim(components: tuple[str, ...]) -> int:
    """Length of the observation vector made of ``components``."""
    return sum(OBS_COMPONENTS[c][0] for c in components)


def obs_slices(components: tuple[str, ...]) -> dict[str, slice]:
    """Where each component sits in the observation vector made of ``components``."""
    out, at = {}, 0
    for name in components:
        out[name] = slice(at, at + OBS_COMPONENTS[name][0])
        at += OBS_COMPONENTS[name][0]
    return out
