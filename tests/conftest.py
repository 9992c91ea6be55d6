import pytest
import torch

#: the slowest test files (each a Ray module, whose tests share one cluster and run on one
#: xdist worker, or a long real training), slowest first.  Only the schedule depends on it: with
#: ``--dist loadgroup --no-loadscope-reorder`` the workers take work in this order, so the long
#: ones start first and the short ones fill in at the end.  Every run prints its slowest tests
#: (``--durations``); update the order when they change.
SLOWEST_FIRST = ["test_sweep.py", "test_train_ray.py", "test_learning.py", "test_multinode.py",
                 "test_object_storage.py", "test_jobs.py", "test_mlflow_server.py",
                 "test_profiling.py", "test_prepare.py"]


def pytest_configure(config):
    """Tests never read or write the user's profile cache (``~/.cache/occprophet``): a test that
    fakes ``profile`` would otherwise leave its fake there for the next real run.  Set in the
    xdist controller (or a plain run) before the workers start, so the workers share one cache,
    and the Ray clusters and CLI subprocesses the tests start inherit it."""
    import os
    import tempfile

    if "PYTEST_XDIST_WORKER" not in os.environ:
        os.environ["OCCPROPHET_CACHE_DIR"] = tempfile.mkdtemp(prefix="occprophet-test-cache-")
        # the `ray start` clusters of the tests start no idle workers either (the embedded
        # ones get this from start_local_ray): on a 2-core CI box every such process is CPU
        # taken from the tests
        from occprophet.train.ray_env import NO_IDLE_WORKERS
        for key, value in NO_IDLE_WORKERS.items():
            os.environ.setdefault(key, value)


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(SLOWEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: file order kept


@pytest.fixture(autouse=True)
def _one_thread():
    """Tests share 2 cores with each other and CI; keep torch to one thread per test."""
    torch.set_num_threads(1)
    yield
