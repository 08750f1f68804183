"""Validation toolkit: compare a mesh with a reference (accuracy), repeated scans of
one limb (repeatability) and whole studies (reproducibility), with the clinical
metrics and thresholds of the method paper (section 2.2.4)."""
