"""``python -m semslam_app`` runs ``semslam-app``."""

import sys

from semslam_app.cli import main

sys.exit(main())
