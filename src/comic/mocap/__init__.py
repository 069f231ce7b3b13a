"""Motion capture: the canonical clip, importers, retargeting, the clip library (paper section 4)."""
