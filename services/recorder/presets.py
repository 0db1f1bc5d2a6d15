"""The synthetic benchmark's presets, in a module of their own: the flags of rws synth and the recorder list
them without importing the renderer (open3d)."""
from __future__ import annotations

# What each preset changes from the SynthConfig defaults (which are the turntable's).
PRESET_DEFAULTS: dict[str, dict] = {"turntable": {}, "tabletop": {"frames_per_video": 40}}
PRESETS = tuple(PRESET_DEFAULTS)


def preset_names() -> list[str]:
    """The presets ``synth.preset_config`` knows (the choices of every --preset/--synth flag)."""
    return list(PRESETS)
