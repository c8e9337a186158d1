"""`python -m supervisor.cli ...`: the same as the `clnet` console script."""
import sys

from supervisor.cli import main

sys.exit(main())
