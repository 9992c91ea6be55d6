"""``occprophet profile --measure --part``: every variant is measured in a fresh process, with
the environment it is asked for (``--compare-env``: the torch allocator's, threads)."""

from occprophet.benchmark import run_benchmark


def test_compare_env_reaches_only_the_compared_variant(monkeypatch):
    value = "1"
    monkeypatch.delenv("THP_MEM_ALLOC_ENABLE", raising=False)
    variants = run_benchmark("cpu-smoke", "voxel-branch", [], repeat=1, warmup=0, threads=1,
                             phases=["forward"], compare_env={"THP_MEM_ALLOC_ENABLE": value},
                             log=lambda _line: None)
    mine, other = (v.results["forward"][0] for v in variants)
    assert "THP_MEM_ALLOC_ENABLE" not in mine["env"]
    assert other["env"]["THP_MEM_ALLOC_ENABLE"] == value
    assert mine["seconds"] > 0 and other["seconds"] > 0 and mine["peak_mb"] > 0
