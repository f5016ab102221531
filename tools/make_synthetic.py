#!/usr/bin/env python
"""Generate an embedded synthetic scene eagerly (otherwise it is generated on first use).

    python tools/make_synthetic.py --scene room0 --output DIR [--seed S] [--depth-noise M] [--depth-holes F]

Progress goes to stderr; stdout stays clean. See semslam/data/synthetic.py for the variants.
"""

import sys

from semslam.data.synthetic import main

if __name__ == "__main__":
    sys.exit(main())
