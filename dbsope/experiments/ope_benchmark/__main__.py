"""``python -m dbsope.experiments.ope_benchmark``."""

from dbsope.experiments.ope_benchmark.cli import main

raise SystemExit(main())
