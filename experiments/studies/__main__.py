"""``python -m experiments.studies ...`` (see :mod:`experiments.studies.cli`)."""
import sys

from experiments.studies.cli import main

sys.exit(main())
