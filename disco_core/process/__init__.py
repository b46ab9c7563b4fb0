"""Processing: per-view precompute, spot detection, resampling into F, hole filling (paper §5-§6)."""
