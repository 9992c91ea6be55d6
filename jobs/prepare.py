"""``ray job submit --working-dir . -- python jobs/prepare.py --root /shared/nuscenes --out /shared/cam4docc-data ...``

A thin entrypoint: the job driver joins the cluster the job runs on (RAY_ADDRESS is set by Ray
Jobs) and runs ``occprophet data prepare`` with the same flags; ``--out`` must be a path every
node sees (a shared file system).
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the submitted working dir

from occprophet.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(["data", "prepare", *sys.argv[1:]]))
