"""The ``faceapp`` command line: argparse over faceapp.pipeline."""
