"""disco_core — measurement processing for DISCO (Goesele et al., SIGGRAPH 2004).

Plain Python library and the ``disco`` CLI. Never imports ``bpy``.
The pipeline (DESIGN.md): virtual rig -> capture dataset -> per-view precompute ->
spot detection -> resampling into F -> hole filling -> model bundle -> relighting.
"""
__version__ = "0.1.0"
