"""Numerical core: numpy/scipy/trimesh only. Arrays in, arrays out; no files, no Qt, no state."""
