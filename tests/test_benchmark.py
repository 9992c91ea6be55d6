"""``occprophet profile --measure --part``: each variant is measured in a fresh process with the
torch environment its own code sets (or the one it is asked to compare)."""


import pytest

import occprophet
from occprophet.benchmark import run_benchmark


@pytest.mark.skipif("THP_MEM_ALLOC_ENABLE" in {k for k, v in occprophet.STARTED_WITH.items() if v},
                    reason="the user's own THP_MEM_ALLOC_ENABLE applies to every variant")
def test_each_variant_runs_with_its_own_torch_environment():
    variants = run_benchmark("cpu-smoke", "voxel-branch", [], repeat=1, warmup=0, threads=1,
                             phases=["forward"], compare_env={"THP_MEM_ALLOC_ENABLE": "0"},
                             log=lambda _line: None)
    mine, other = (v.results["forward"][0] for v in variants)
    # this package's default (set before torch is imported), and the compared value
    assert mine["env"]["THP_MEM_ALLOC_ENABLE"] == occprophet.TORCH_ENV_DEFAULTS["THP_MEM_ALLOC_ENABLE"]
    assert other["env"]["THP_MEM_ALLOC_ENABLE"] == "0"
    assert mine["seconds"] > 0 and other["seconds"] > 0 and mine["peak_mb"] > 0
