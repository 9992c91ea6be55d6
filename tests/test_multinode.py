"""Multi-node Ray on loopback: a head (driver and Train controller only, 0 CPUs) and 3 one-CPU
worker nodes, each a `ray start --block` in its own process group, token auth on for every
process.  A 2-worker STRICT_SPREAD run of `occprophet train` lands on two different nodes; one of
them is SIGKILLed after the first checkpoint and Ray Train fault tolerance restarts the worker
group on the two surviving nodes, resuming from the checkpoint to the final step."""

import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
from mlflow import MlflowClient
from ports import allocate_ports
from process_groups import stop_group
from waiting import PATIENCE_S, exited, wait_for

# one xdist group per Ray module: its tests share one cluster, on one worker (README)
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("ray-multinode")]
RAY = str(Path(sys.executable).parent / "ray")
WORKER_NODES = ("a", "b", "c")  # custom resource node_<name> tells them apart
MAX_STEPS = 6
OVERRIDES = {"data.train_sequences": 12, "data.val_sequences": 2, "train.val_every": 2,
             "train.log_every": 2, "train.warmup_iters": 2}
WORKER_PORTS_PER_NODE = 16  # Ray worker processes (prestarted, actors, restarts) of one node
NODE_START_ATTEMPTS = 3

# The test process never imports ray: the auth token is cached per process, so every cluster
# query runs in this long-lived helper started with the cluster's environment.
PROBE = r"""
import json, sys
from ray.util.state import list_actors, list_nodes, list_placement_groups
address = sys.argv[1]
for line in sys.stdin:
    try:
        if line.strip() == "placement_groups":
            out = [{"placement_group_id": g.placement_group_id, "state": g.state, "stats": g.stats}
                   for g in list_placement_groups(address=address, detail=True, limit=10000)]
        elif line.strip() == "nodes":
            out = [{"node_id": n.node_id, "state": n.state, "is_head": n.is_head_node,
                    "resources": n.resources_total} for n in list_nodes(address=address, detail=True)]
        else:
            out = [{"actor_id": a.actor_id, "node_id": a.node_id, "state": a.state, "pid": a.pid,
                    "placement_group_id": a.placement_group_id, "death_cause": a.death_cause}
                   for a in list_actors(address=address, detail=True, limit=10000,
                                        filters=[("class_name", "=", "RayTrainWorker")])]
    except Exception as e:  # not up yet, or a transient state-API error: the caller retries
        out = {"error": repr(e)}
    print(json.dumps(out), flush=True)
"""


def _short_dir(base: Path, name: str) -> Path:
    """A Ray --temp-dir: under the pytest tmp dir unless that is too long for the Unix socket
    paths Ray puts in it (107 bytes including session_<date>_<pid>/sockets/plasma_store)."""
    path = base / name
    if len(str(path)) > 40:
        path = Path(tempfile.mkdtemp(prefix=f"ray-{name}-"))
    path.mkdir(parents=True, exist_ok=True)
    return path


class Cluster:
    def __init__(self, root: Path):
        self.root, self.logs = root, root / "logs"
        self.logs.mkdir()
        self.env = {**os.environ, "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(16),
                    "RAY_USAGE_STATS_ENABLED": "0",
                    # a SIGKILLed raylet is declared dead after ~5 s instead of ~15 s; a live but
                    # busy one still has 5 consecutive 5-s timeouts to answer
                    "RAY_health_check_period_ms": "1000", "RAY_health_check_timeout_ms": "5000",
                    "RAY_health_check_failure_threshold": "5",
                    # SIGTERM stops a node at once instead of draining it for 30 s first
                    "RAY_GRACEFUL_SHUTDOWN_DRAIN_TIMEOUT_S": "0"}
        self.env.pop("RAY_AUTH_TOKEN_PATH", None)
        # all at once, so no two nodes get the same port while the first has not bound it yet
        # (with spares for restarted node starts)
        self.ports = iter(allocate_ports(9 + WORKER_PORTS_PER_NODE + (6 + WORKER_PORTS_PER_NODE)
                                          * len(WORKER_NODES) * NODE_START_ATTEMPTS))
        self.procs: dict[str, subprocess.Popen] = {}
        self.cleanup_dirs: list[Path] = []
        self.probe: subprocess.Popen | None = None

    def _node_args(self, name: str, head: bool) -> list[str]:
        own = [next(self.ports) for _ in range(9 if head else 6)]
        workers = [next(self.ports) for _ in range(WORKER_PORTS_PER_NODE)]
        temp = _short_dir(self.root, name)
        if not str(temp).startswith(str(self.root)):
            self.cleanup_dirs.append(temp)
        args = [f"--node-manager-port={own[0]}", f"--object-manager-port={own[1]}",
                f"--dashboard-agent-listen-port={own[2]}", f"--dashboard-agent-grpc-port={own[3]}",
                f"--runtime-env-agent-port={own[4]}", f"--metrics-export-port={own[5]}",
                f"--worker-port-list={','.join(map(str, workers))}",
                f"--temp-dir={temp}",  # Ray allows one per node: each node's logs apart
                # Ray advertises the host's own IP for 127.0.0.1 (services.resolve_ip_for_localhost):
                # every node still runs on this machine
                "--node-ip-address=127.0.0.1", f"--object-store-memory={100 * 2**20}",
                "--disable-usage-stats", "--block"]
        if head:
            self.gcs, self.dashboard = f"127.0.0.1:{own[6]}", f"http://127.0.0.1:{own[7]}"
            # every process of the cluster inherits it: Ray's in-cluster state-API lookups
            # (Train's PlacementGroupCleaner) otherwise auto-detect a cluster through the default
            # /tmp/ray and `ps`, i.e. possibly another one on this machine
            self.env["RAY_ADDRESS"] = self.gcs
            args += ["--head", f"--port={own[6]}", f"--dashboard-port={own[7]}",
                     f"--ray-client-server-port={own[8]}", "--dashboard-host=127.0.0.1",
                     "--include-dashboard=true", "--num-cpus=0"]
        else:
            args += [f"--address={self.gcs}", "--num-cpus=1",
                     f"--resources={json.dumps({f'node_{name}': 1})}"]
        return args

    def _start(self, name: str, head: bool = False) -> None:
        log = open(self.logs / f"{name}.log", "a")
        self.procs[name] = subprocess.Popen(
            [RAY, "start", *self._node_args(name, head)], env=self.env, stdout=log,
            stderr=subprocess.STDOUT, start_new_session=True)  # own group: kill it, nothing else

    def log(self, name: str, tail: int = 3000) -> str:
        return (self.logs / f"{name}.log").read_text(errors="replace")[-tail:]

    def start(self) -> None:
        self._start("head", head=True)
        host, port = self.gcs.split(":")

        def gcs_accepts() -> bool:
            try:
                socket.create_connection((host, int(port)), timeout=1).close()
                return True
            except OSError:
                return False

        head_died = exited(self.procs["head"], "the head's `ray start`")
        wait_for("the head's GCS to accept connections", gcs_accepts, died=head_died,
                 log=lambda: self.log("head"))
        self.probe = subprocess.Popen([sys.executable, "-c", PROBE, self.dashboard], env=self.env,
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                      stderr=subprocess.DEVNULL, text=True, start_new_session=True)
        # workers start once the head is up: 4 nodes starting at once overload 2 cores
        wait_for("the head node to be ALIVE in the state API", self.alive_nodes, died=head_died,
                 log=lambda: self.log("head"), poll_s=1)
        attempts = dict.fromkeys(WORKER_NODES, 1)
        for name in WORKER_NODES:
            self._start(name)

        def complete() -> bool:
            for name in WORKER_NODES:
                if self.procs[name].poll() is not None:
                    # `ray start` gave up, typically because on a busy machine the node's
                    # dashboard agent missed the raylet's fixed 15-s port-file window: retry
                    assert attempts[name] < NODE_START_ATTEMPTS, f"node {name}: " + self.log(name)
                    stop_group(self.procs.pop(name))  # leftovers of the failed attempt
                    attempts[name] += 1
                    self._start(name)
            return len(self.alive_nodes()) == 1 + len(WORKER_NODES)

        wait_for(f"all {1 + len(WORKER_NODES)} nodes ALIVE", complete, died=head_died,
                 log=lambda: f"alive: {self.alive_nodes()}\n" + self.log("head"), poll_s=1)

    def query(self, what: str):
        """The state API's answer (a list) to ``what``, asked again while it answers an error."""
        last = {}

        def answer():
            self.probe.stdin.write(what + "\n")
            self.probe.stdin.flush()
            line = self.probe.stdout.readline()
            assert line, "the state-API probe exited"
            last["out"] = json.loads(line)
            return None if isinstance(last["out"], dict) else [last["out"]]

        return wait_for(f"the state API to answer {what!r}", answer,
                        log=lambda: f"last answer: {last.get('out')}", poll_s=1)[0]

    def alive_nodes(self) -> dict[str, str]:
        """node id -> our name ('head', 'a', 'b', 'c') of the ALIVE nodes."""
        names = {}
        for n in self.query("nodes"):
            if n["state"] == "ALIVE":
                tag = [k[5:] for k in n["resources"] if k.startswith("node_") and k[5:] in WORKER_NODES]
                names[n["node_id"]] = "head" if n["is_head"] else (tag[0] if tag else "?")
        return names

    def kill_node(self, name: str) -> None:
        """SIGKILL a whole node at once (raylet, agents, its workers) and wait until it is gone."""
        proc = self.procs.pop(name)  # teardown must not signal this group id again
        stop_group(proc, signal.SIGKILL)

    def stop(self) -> None:
        if self.probe is not None:
            self.probe.stdin.close()
            stop_group(self.probe)
        for name in [*WORKER_NODES, "head"]:  # workers first: the head's GCS sees them leave
            if name in self.procs:
                stop_group(self.procs.pop(name))
        for path in self.cleanup_dirs:
            shutil.rmtree(path, ignore_errors=True)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    cluster = Cluster(tmp_path_factory.mktemp("mn"))
    try:
        cluster.start()
        yield cluster
    finally:
        cluster.stop()


def _registered(run_dir: Path, step: int) -> bool:
    """Ray Train has recorded the checkpoint of ``step`` (so a restart finds it)."""
    snapshot = run_dir / "checkpoint_manager_snapshot.json"
    return snapshot.exists() and f"checkpoint_step={step:07d}" in snapshot.read_text()


def _worker_groups(cluster: Cluster) -> list[list[dict]]:
    """The RayTrainWorker actors ever started, one list per worker group (placement group), in
    start order."""
    groups: dict[str, list[dict]] = {}
    for actor in cluster.query("workers"):
        groups.setdefault(actor["placement_group_id"], []).append(actor)
    pgs = cluster.query("placement_groups")
    created = {g["placement_group_id"]: int(g["stats"]["creation_request_received_ns"]) for g in pgs}
    return [groups[pg] for pg in sorted(groups, key=created.__getitem__)]


def test_strict_spread_run_survives_a_killed_node_on_the_spare_node(cluster):
    root = cluster.root
    uri = f"sqlite:///{root / 'mlflow.db'}"
    # every node is a process on this machine, so a local directory is the shared storage
    # that multi-node Ray Train requires (NFS or s3:// on a real cluster)
    storage, name = root / "ray", "multinode"
    args = [sys.executable, "-m", "occprophet.cli", "train", "--preset", "cpu-smoke",
            "--address", cluster.gcs, "--workers", "2", "--placement-strategy", "STRICT_SPREAD",
            "--max-steps", str(MAX_STEPS), "--max-failures", "3", "--storage", str(storage),
            "--name", name, "--mlflow-uri", uri, "--json"]
    for key, value in OVERRIDES.items():
        args += ["--set", f"{key}={value}"]
    out, err = open(root / "driver.out", "w"), open(root / "driver.err", "w")
    start = time.perf_counter()
    driver = subprocess.Popen(args, env=cluster.env, stdout=out, stderr=err,
                              start_new_session=True)

    def driver_log() -> str:
        return ((root / "driver.err").read_text(errors="replace")[-4000:]
                + (root / "driver.out").read_text(errors="replace")[-2000:])

    try:
        wait_for("the run's checkpoint of step 2 to be registered",
                 lambda: _registered(storage / name, 2), died=exited(driver, "the driver"),
                 log=driver_log)
        nodes = cluster.alive_nodes()
        before = [a for a in _worker_groups(cluster)[-1] if a["state"] == "ALIVE"]
        before_nodes = sorted(nodes[a["node_id"]] for a in before)
        assert len(before) == 2 and len(set(before_nodes)) == 2, before
        assert "head" not in before_nodes  # the head has no CPU: driver and controller only
        victim = before_nodes[0]
        assert driver.poll() is None, "the run finished before the node kill\n" + driver_log()
        killed_at = time.perf_counter() - start
        cluster.kill_node(victim)

        driver.wait(timeout=PATIENCE_S)
    finally:
        if driver.poll() is None:
            stop_group(driver, signal.SIGINT)
        out.close(), err.close()
    wall = time.perf_counter() - start
    assert driver.returncode == 0, driver_log()
    stdout = (root / "driver.out").read_text()
    summary = json.JSONDecoder().raw_decode(stdout[stdout.rindex("\n{") + 1:])[0]  # --json
    assert summary["error"] is None and summary["steps"] == MAX_STEPS, summary

    groups = _worker_groups(cluster)
    after = groups[-1]
    after_nodes = sorted(nodes[a["node_id"]] for a in after)
    survivors = sorted(set(WORKER_NODES) - {victim})
    assert len(groups) >= 2, groups  # a restarted worker group
    assert after_nodes == survivors, (after_nodes, survivors)  # one per surviving node
    run = MlflowClient(uri).get_run(summary["mlflow_run_id"])
    resumed = int(run.data.tags["occprophet.resumed_from_step"])
    assert resumed >= 2
    assert f"resumed from step {resumed}/{MAX_STEPS}" in (root / "driver.err").read_text()
    assert int(run.data.tags["occprophet.starts"]) >= 2  # the same MLflow run, re-opened
    assert run.info.status == "FINISHED"
    assert (storage / name / f"checkpoint_step={MAX_STEPS:07d}").is_dir()

    report = {
        "nodes_before": {nodes[a["node_id"]]: a["node_id"] for a in before},
        "killed_node": victim, "killed_at_s": round(killed_at, 1),
        "nodes_after": {nodes[a["node_id"]]: a["node_id"] for a in after},
        "worker_groups": len(groups), "resumed_from_step": resumed,
        "final_step": summary["steps"], "wall_s": round(wall, 1),
        "mlflow_run_id": summary["mlflow_run_id"],
    }
    (root / "multinode_summary.json").write_text(json.dumps(report, indent=2))
    print(f"\nMULTINODE: workers on {report['nodes_before']} -> killed node {victim} at "
          f"{report['killed_at_s']} s -> restarted on {report['nodes_after']}, resumed from step "
          f"{resumed}, final step {summary['steps']}/{MAX_STEPS}, {len(groups)} worker group(s), "
          f"wall {report['wall_s']} s  ({root / 'multinode_summary.json'})")
