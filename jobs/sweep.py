"""``ray job submit --working-dir . -- python jobs/sweep.py tune_spaces/components.yaml --storage /shared/sweeps ...``

A thin entrypoint: the job driver joins the cluster the job runs on (RAY_ADDRESS is set by Ray
Jobs) and runs ``occprophet sweep`` with the same flags.
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the submitted working dir

from occprophet.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(["sweep", *sys.argv[1:]]))
