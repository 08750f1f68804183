"""Dense reconstruction backends (built-in CPU stereo + fusion, OpenMVS)."""
