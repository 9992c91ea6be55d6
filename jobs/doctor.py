"""``ray job submit --working-dir . -- python jobs/doctor.py [--quick]``: check the cluster
before a long job (``occprophet doctor``)."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the submitted working dir

from occprophet.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(["doctor", *sys.argv[1:]]))
