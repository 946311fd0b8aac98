#!/usr/bin/env python
"""The device-portable benchmark: the same as `clnerf bench` (see --help).

    python tools/bench.py --quick
    python tools/bench.py --json out/bench.json --markdown out/bench.md
    python tools/bench.py --data /path/to/nerf_synthetic/lego --all-devices --json out/bench.json
"""

import sys
from pathlib import Path

try:
    from clnerf.bench.cli import main
except ImportError:  # a source checkout without clnerf installed
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    from clnerf.bench.cli import main

if __name__ == "__main__":
    sys.exit(main())
