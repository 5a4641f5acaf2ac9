"""`python -m benchmarks`: run every benchmark script and regenerate BENCHMARKS.md."""

import sys

from benchmarks.run_all import main

sys.exit(main())
