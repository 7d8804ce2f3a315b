"""Developer tools (e.g. ``python -m faceapp.tools.build_template``)."""
