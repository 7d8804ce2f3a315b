"""One module per ``faceapp`` sub-command (see faceapp.cli.main for the protocol)."""
