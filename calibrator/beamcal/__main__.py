import sys

from .runtime import tune_process

tune_process()          # before numpy is imported (see beamcal.runtime)
from .cli import main  # noqa: E402

sys.exit(main())
