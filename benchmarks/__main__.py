"""``python -m benchmarks``: run the benchmark table (see :mod:`benchmarks.run`)."""

from benchmarks.run import main

raise SystemExit(main())
