"""``python -m faceapp`` is the ``faceapp`` command."""

from faceapp.cli.main import main

raise SystemExit(main())
