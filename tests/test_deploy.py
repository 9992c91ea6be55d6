"""docker/ stays consistent with pyproject.toml, with itself and with the real CLI.

No Docker engine or Kubernetes is needed: the Dockerfile, compose.yaml and the KubeRay manifests
are read as text/YAML, and every `occprophet <verb> ...` / `python jobs/<x>.py ...` command they
(and docker/README.md) contain is parsed by `occprophet.cli.build_parser()`.
"""

import argparse
import contextlib
import io
import json
import re
import shlex
from pathlib import Path

import pytest
import yaml
from packaging.requirements import Requirement
from packaging.specifiers import SpecifierSet
from packaging.version import Version

from occprophet.cli import build_parser

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    tomllib = pytest.importorskip("tomli")

REPO = Path(__file__).resolve().parents[1]
DOCKER = REPO / "docker"
DOCKERFILE = DOCKER / "Dockerfile"
COMPOSE = DOCKER / "compose.yaml"
KUBERAY = DOCKER / "kuberay"
RAY_SERVICES = ("ray-head", "ray-worker")
#: verbs colleagues are adding to occprophet.cli; commands using them skip until they land
PENDING_VERBS = {"sweep", "mlflow-server"}


# --------------------------------------------------------------------------- helpers

def _pyproject() -> dict:
    return tomllib.loads((REPO / "pyproject.toml").read_text())


def _requirement(name: str) -> Requirement:
    for line in _pyproject()["project"]["dependencies"]:
        req = Requirement(line)
        if req.name == name:
            return req
    raise AssertionError(f"pyproject.toml has no dependency {name!r}")


def _dockerfile_lines() -> list[str]:
    """Instructions with line continuations joined, comments dropped."""
    text = re.sub(r"\\\n", " ", DOCKERFILE.read_text())
    return [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]


def _dockerfile_args() -> dict[str, str]:
    return dict(re.findall(r"^ARG\s+(\w+)=(\S+)", DOCKERFILE.read_text(), flags=re.M))


def _base_tag() -> tuple[str, str, str]:
    """(ray version, python tag, accelerator) of the default base image tag."""
    tag = _dockerfile_args()["RAY_TAG"]
    m = re.fullmatch(r"(\d+\.\d+\.\d+)-py(3\d+)-(cu\d+|cpu)", tag)
    assert m, f"RAY_TAG={tag!r}: want <ray>-py3XY-cuXXX|cpu (pinned python and CUDA, no -gpu alias)"
    return m.groups()


_VAR = re.compile(r"\$\{(\w+)(?:(:?[-?])([^}]*))?\}")


def _interpolate(obj, env: dict | None = None):
    """Compose-style ${X}, ${X:-default}, ${X:?message}; unset required/plain vars -> 'dummy'."""
    env = env or {}
    if isinstance(obj, dict):
        return {k: _interpolate(v, env) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_interpolate(v, env) for v in obj]
    if not isinstance(obj, str):
        return obj

    def sub(m):
        name, op, arg = m.groups()
        if name in env:
            return env[name]
        return arg if op and op.endswith("-") else "dummy"

    return _VAR.sub(sub, obj).replace("$$", "$")


def _compose_raw() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def _compose() -> dict:
    return _interpolate(_compose_raw())


def _environment(service: dict) -> dict:
    env = service.get("environment") or {}
    if isinstance(env, list):
        env = dict(item.split("=", 1) for item in env)
    return env


def _size_bytes(text: str) -> float:
    m = re.fullmatch(r"(\d+(?:\.\d+)?)\s*([kmgt]?)i?b?", str(text).strip().lower())
    assert m, f"unreadable size {text!r}"
    return float(m[1]) * 1024 ** "bkmgt".index(m[2] or "b")


def _kube_docs() -> list[tuple[str, dict]]:
    docs = []
    for path in sorted(KUBERAY.glob("*.yaml")):
        docs += [(path.name, d) for d in yaml.safe_load_all(path.read_text()) if d is not None]
    return docs


def _kind(kind: str) -> list[dict]:
    return [d for _, d in _kube_docs() if d.get("kind") == kind]


def _cluster_specs() -> list[tuple[str, dict]]:
    specs = [(f"RayCluster/{d['metadata']['name']}", d["spec"]) for d in _kind("RayCluster")]
    specs += [(f"RayJob/{d['metadata']['name']}", d["spec"]["rayClusterSpec"])
              for d in _kind("RayJob") if "rayClusterSpec" in d["spec"]]
    return specs


def _pod_templates(spec: dict) -> list[tuple[str, dict]]:
    pods = [("head", spec["headGroupSpec"]["template"]["spec"])]
    pods += [(g["groupName"], g["template"]["spec"]) for g in spec.get("workerGroupSpecs", [])]
    return pods


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _parser_verbs() -> set[str]:
    verbs = set(_subparsers(build_parser()))
    assert verbs, "occprophet.cli.build_parser() has no subcommands"
    return verbs


def _strict_parser() -> argparse.ArgumentParser:
    """The real parser, with flag abbreviations off: `--mlflow` must not pass for `--mlflow-uri`."""
    parser = build_parser()
    todo = [parser]
    while todo:
        p = todo.pop()
        p.allow_abbrev = False
        todo += _subparsers(p).values()
    return parser


def _require_verb(where: str, verb: str) -> None:
    if verb in _parser_verbs():
        return
    if verb in PENDING_VERBS:
        pytest.skip(f"occprophet.cli has no '{verb}' verb yet (used by {where})")
    pytest.fail(f"{where}: occprophet.cli has no verb '{verb}'")


def _readme_command_lines() -> list[str]:
    text = (DOCKER / "README.md").read_text()
    lines = []
    for block in re.findall(r"```(?:bash|sh|console)?\n(.*?)```", text, flags=re.S):
        lines += [ln for ln in re.sub(r"\\\n", " ", block).splitlines() if ln.strip()]
    return lines


def _cli_calls(where: str, argv: list[str]) -> list[tuple[str, list[str]]]:
    """Every `occprophet ...` and `python jobs/<x>.py ...` inside one shell command line."""
    calls, operators = [], {"&&", "||", ";", "|"}
    for i, tok in enumerate(argv):
        if tok == "occprophet" or (tok in ("python", "python3") and i + 1 < len(argv)
                                   and re.fullmatch(r"jobs/[\w-]+\.py", argv[i + 1])):
            rest = argv[i:]
            end = next((j for j, t in enumerate(rest) if t in operators), len(rest))
            calls.append((where, rest[:end]))
    return calls


def _docker_commands() -> list[tuple[str, list[str]]]:
    calls = []
    for name, service in _compose().get("services", {}).items():
        cmd = service.get("command")
        if cmd:
            calls += _cli_calls(f"compose.yaml:{name}",
                                cmd if isinstance(cmd, list) else shlex.split(cmd))
    for job in _kind("RayJob"):
        calls += _cli_calls(f"kuberay:RayJob/{job['metadata']['name']}",
                            shlex.split(job["spec"]["entrypoint"]))
    for line in _dockerfile_lines():
        if line.startswith("CMD ["):
            calls += _cli_calls("Dockerfile:CMD", json.loads(line[3:]))
    for line in _readme_command_lines():
        calls += _cli_calls("README.md", shlex.split(line, comments=True))
    return calls


def _collected_commands():
    try:
        calls = _docker_commands()
    except Exception as err:  # surface a broken file as a failing case, not a collection error
        return [pytest.param(None, err, id="unreadable-docker-files")]
    return [pytest.param(where, argv, id=f"{where}:{' '.join(argv[:3])}") for where, argv in calls]


def _cli_argv(where: str, argv: list[str]) -> list[str]:
    """The argv for build_parser() of one collected call; skips a call whose verb is pending.

    jobs/<x>.py forwards to `occprophet.cli.main([<verb>, *sys.argv[1:]])`: the verb is read
    from the file. A missing script fails, unless it is the entrypoint of a pending verb.
    """
    if argv[0] == "occprophet":
        _require_verb(where, argv[1])
        return argv[1:]
    path = REPO / argv[1]
    if not path.exists():
        if path.stem in PENDING_VERBS and path.stem not in _parser_verbs():
            pytest.skip(f"occprophet.cli has no '{path.stem}' verb yet (used by {where})")
        pytest.fail(f"{where}: {argv[1]} does not exist")
    m = re.search(r"""main\(\[\s*["']([\w-]+)["']""", path.read_text())
    assert m, f"{argv[1]} does not forward to occprophet.cli.main([<verb>, ...])"
    _require_verb(where, m[1])
    return [m[1], *argv[2:]]


# --------------------------------------------------------------------------- Dockerfile

def test_dockerfile_base_is_rayproject_ray_with_the_pinned_tag_arg():
    froms = [ln for ln in _dockerfile_lines() if ln.upper().startswith("FROM ")]
    assert froms == ["FROM rayproject/ray:${RAY_TAG}"]
    _base_tag()  # pinned python + accelerator


def test_dockerfile_ray_version_satisfies_pyproject_ray_bound():
    ray_version, _, _ = _base_tag()
    req = _requirement("ray")
    assert req.specifier.contains(ray_version), f"image Ray {ray_version} vs pyproject {req}"


def test_dockerfile_python_satisfies_requires_python():
    _, py, _ = _base_tag()
    python = f"{py[0]}.{py[1:]}"
    assert SpecifierSet(_pyproject()["project"]["requires-python"]).contains(python)


@pytest.mark.parametrize("name,arg", [("torch", "TORCH_VERSION"),
                                      ("torchvision", "TORCHVISION_VERSION")])
def test_dockerfile_torch_pins_satisfy_pyproject_bounds(name, arg):
    pinned = _dockerfile_args()[arg]
    Version(pinned)
    assert _requirement(name).specifier.contains(pinned), f"{arg}={pinned} vs {_requirement(name)}"


def test_dockerfile_torch_index_matches_the_base_image_accelerator():
    _, _, accel = _base_tag()
    index = _dockerfile_args()["TORCH_INDEX_URL"]
    assert index.rstrip("/").endswith(f"/whl/{accel}"), f"{index} for a -{accel} base image"
    install = next(ln for ln in _dockerfile_lines() if "torch==${TORCH_VERSION}" in ln)
    assert "${TORCH_INDEX_URL}" in install and "torchvision==${TORCHVISION_VERSION}" in install


def test_dockerfile_final_user_is_ray_not_root():
    users = [ln.split()[1] for ln in _dockerfile_lines() if ln.upper().startswith("USER ")]
    assert users and users[-1] == "ray"


def test_dockerfile_copies_pyproject_before_source_and_installs_server_and_gpu_extras():
    lines = _dockerfile_lines()
    copies = [(i, ln) for i, ln in enumerate(lines) if ln.upper().startswith("COPY ")]
    sources = {i: [a for a in ln.split()[1:-1] if not a.startswith("--")] for i, ln in copies}
    first_pyproject = min(i for i, srcs in sources.items() if "pyproject.toml" in srcs)
    first_source = min(i for i, srcs in sources.items()
                        if {"occprophet", "occprophet/", ".", "./"} & set(srcs))
    deps = [i for i, ln in enumerate(lines) if ln.startswith("RUN ") and "pip install" in ln
            and "pyproject.toml" in ln]
    # pyproject.toml alone, then its dependencies installed, then the source: layer caching
    assert deps and first_pyproject < deps[0] < first_source, \
        "COPY pyproject.toml + RUN pip install <its dependencies> must come before the source"
    install = [i for i, ln in enumerate(lines)
               if re.search(r"pip install .*['\"]\.\[server,gpu\]['\"]", ln)]
    assert install and install[-1] > first_source
    assert {"server", "gpu"} <= set(_pyproject()["project"]["optional-dependencies"])
    for src in {src for srcs in sources.values() for src in srcs}:  # everything the Dockerfile copies exists in the build context
        assert (REPO / src).exists(), f"COPY {src}: not in the repository"


def test_dockerignore_excludes_local_state_but_not_what_the_dockerfile_copies():
    ignore = DOCKER / "Dockerfile.dockerignore"
    patterns = [ln.strip() for ln in ignore.read_text().splitlines()
                if ln.strip() and not ln.startswith("#")]
    for needed in (".git", ".venv", "outputs", "mlflow.db", "mlartifacts", "**/__pycache__",
                   ".pytest_cache"):
        assert needed in patterns, f"{ignore.name} should exclude {needed}"
    copied = {src.split("/")[0] for ln in _dockerfile_lines() if ln.upper().startswith("COPY ")
              for src in ln.split()[1:-1] if not src.startswith("--")}
    for src in copied:
        hit = [p for p in patterns if not p.startswith("!") and Path(src).match(p.rstrip("/"))]
        assert not hit, f"{src} is copied by the Dockerfile but excluded by {hit}"


def test_every_ray_image_tag_and_rayversion_under_docker_matches_the_dockerfile():
    ray_version, _, _ = _base_tag()
    found = {}
    for path in DOCKER.rglob("*"):
        if path.is_file() and path.suffix in ("", ".yaml", ".md", ".dockerignore"):
            text = path.read_text()
            for v in re.findall(r"(\d+\.\d+\.\d+)-py3\d+", text) + \
                    re.findall(r"rayVersion:\s*['\"]?([\d.]+)", text):
                found.setdefault(v, set()).add(str(path.relative_to(DOCKER)))
    assert set(found) == {ray_version}, f"Ray versions under docker/: {found}"


# --------------------------------------------------------------------------- YAML

@pytest.mark.parametrize("path", sorted(DOCKER.rglob("*.yaml")), ids=lambda p: p.name)
def test_every_yaml_under_docker_parses_to_mappings(path):
    docs = [d for d in yaml.safe_load_all(path.read_text()) if d is not None]
    assert docs and all(isinstance(d, dict) for d in docs), path


# --------------------------------------------------------------------------- compose

def test_compose_defines_ray_mlflow_postgres_services_and_named_volumes():
    compose = _compose()
    assert set(compose["services"]) == {"ray-head", "ray-worker", "postgres", "mlflow"}
    assert {"shared", "pgdata"} <= set(compose["volumes"])
    assert "pgdata:/var/lib/postgresql/data" in compose["services"]["postgres"]["volumes"]


def test_compose_publishes_every_port_on_loopback_by_default():
    published = 0
    for name, service in _compose()["services"].items():
        for port in service.get("ports", []):
            assert isinstance(port, str) and port.startswith("127.0.0.1:"), \
                f"{name}: port {port!r} must bind 127.0.0.1 unless an env var says otherwise"
            published += 1
    assert published >= 2  # dashboard and MLflow
    raw_ports = [p for s in _compose_raw()["services"].values() for p in s.get("ports", [])]
    assert all(re.match(r"\$\{\w+:-127\.0\.0\.1\}:", p) for p in raw_ports), raw_ports


def test_compose_ray_services_use_token_auth_with_a_required_token():
    raw, compose = _compose_raw(), _compose()
    for name in RAY_SERVICES:
        assert _environment(compose["services"][name])["RAY_AUTH_MODE"] == "token", name
        token = _environment(raw["services"][name])["RAY_AUTH_TOKEN"]
        assert re.fullmatch(r"\$\{RAY_AUTH_TOKEN:\?[^}]+\}", token), \
            f"{name}: RAY_AUTH_TOKEN must come from the environment, required, no default"


def test_compose_ray_services_set_shm_size_of_at_least_1gb():
    for name in RAY_SERVICES:
        shm = _compose()["services"][name].get("shm_size")
        assert shm is not None and _size_bytes(shm) >= 1024 ** 3, f"{name}: shm_size={shm!r}"


def test_compose_shared_volume_is_mounted_at_shared_on_ray_nodes_and_mlflow():
    for name in (*RAY_SERVICES, "mlflow"):
        assert "shared:/shared" in _compose()["services"][name]["volumes"], name


def test_compose_head_and_worker_commands_agree_on_the_gcs_port():
    services = _compose()["services"]
    head, worker = services["ray-head"]["command"], services["ray-worker"]["command"]
    assert head[:3] == ["ray", "start", "--head"]
    for flag in ("--dashboard-host=0.0.0.0", "--num-gpus=0", "--block", "--disable-usage-stats"):
        assert flag in head
    port = next(a.split("=", 1)[1] for a in head if a.startswith("--port="))
    assert worker[:2] == ["ray", "start"] and "--block" in worker
    assert f"--address=ray-head:{port}" in worker


def test_compose_worker_is_scalable_and_reserves_nvidia_gpus():
    worker = _compose()["services"]["ray-worker"]
    # a fixed name or host port would make `--scale ray-worker=N` fail for N > 1
    assert "container_name" not in worker and not worker.get("ports")
    devices = worker["deploy"]["resources"]["reservations"]["devices"]
    assert any(d.get("driver") == "nvidia" and "gpu" in d.get("capabilities", []) for d in devices)


def test_compose_mlflow_serves_from_the_postgres_service_after_its_healthcheck():
    raw, compose = _compose_raw(), _compose()
    services = compose["services"]
    postgres, mlflow = services["postgres"], services["mlflow"]
    assert postgres["image"] == "postgres:16" and postgres["healthcheck"]["test"]
    assert mlflow["depends_on"]["postgres"]["condition"] == "service_healthy"
    cmd = mlflow["command"]
    assert cmd[:2] == ["occprophet", "mlflow-server"]
    opt = {cmd[i]: cmd[i + 1] for i in range(2, len(cmd) - 1) if cmd[i].startswith("--")}
    db = _environment(postgres)
    m = re.fullmatch(r"postgresql://([^:]+):([^@]+)@([^:/]+):5432/(\w+)", opt["--backend-store-uri"])
    assert m, opt["--backend-store-uri"]
    assert (m[1], m[3], m[4]) == (db["POSTGRES_USER"], "postgres", db["POSTGRES_DB"])
    raw_uri = raw["services"]["mlflow"]["command"][cmd.index("--backend-store-uri") + 1]
    assert "${POSTGRES_PASSWORD" in raw_uri  # the same secret as the database, not a literal
    assert opt["--artifacts-destination"].startswith("/shared/")
    assert opt["--host"] == "0.0.0.0"
    for name in RAY_SERVICES:  # the nodes reach the server by its service name and port
        assert _environment(services[name])["MLFLOW_TRACKING_URI"] == f"http://mlflow:{opt['--port']}"


# --------------------------------------------------------------------------- KubeRay

def test_kuberay_manifests_parse_and_name_every_object():
    docs = _kube_docs()
    for file, doc in docs:
        assert doc.get("apiVersion") and doc.get("kind") and doc.get("metadata", {}).get("name"), file
    kinds = {d["kind"] for _, d in docs}
    assert {"RayCluster", "RayJob", "PersistentVolumeClaim"} <= kinds
    for file, doc in docs:
        if doc["kind"] in ("RayCluster", "RayJob"):
            assert doc["apiVersion"] == "ray.io/v1", file


def test_kuberay_cluster_specs_use_the_dockerfile_ray_version_and_one_image():
    ray_version, _, _ = _base_tag()
    specs = _cluster_specs()
    assert len(specs) >= 2  # the RayCluster and the RayJob's rayClusterSpec
    for where, spec in specs:
        assert spec["rayVersion"] == ray_version, where
        images = {pod["containers"][0]["image"] for _, pod in _pod_templates(spec)}
        assert len(images) == 1 and all(images), f"{where}: {images}"
        assert f"ray{ray_version}-" in images.pop(), f"{where}: the image tag names its Ray version"


def test_kuberay_rayStartParams_exist_and_are_strings():
    for where, spec in _cluster_specs():  # map[string]string in the CRD; older CRDs require it
        groups = [spec["headGroupSpec"], *spec["workerGroupSpecs"]]
        for group in groups:
            params = group["rayStartParams"]
            assert isinstance(params, dict), where
            assert all(isinstance(v, str) for v in params.values()), f"{where}: {params}"
        assert spec["headGroupSpec"]["rayStartParams"].get("num-gpus") == "0", where


def test_kuberay_gpu_worker_group_replicas_are_ordered_and_request_gpus():
    for where, spec in _cluster_specs():
        groups = {g["groupName"]: g for g in spec["workerGroupSpecs"]}
        assert "gpu-workers" in groups, where
        for name, g in groups.items():
            assert 0 <= g["minReplicas"] <= g["replicas"] <= g["maxReplicas"], f"{where}/{name}"
        limits = groups["gpu-workers"]["template"]["spec"]["containers"][0]["resources"]["limits"]
        assert int(limits["nvidia.com/gpu"]) >= 1, where


def test_kuberay_clusters_autoscale_and_use_token_auth():
    for where, spec in _cluster_specs():
        assert spec["enableInTreeAutoscaling"] is True, where
        assert isinstance(spec["autoscalerOptions"], dict), where
        assert spec["authOptions"]["mode"] == "token", where


def test_kuberay_pods_mount_a_readwritemany_pvc_at_shared_and_point_at_mlflow():
    claims = {d["metadata"]["name"]: d for d in _kind("PersistentVolumeClaim")}
    for where, spec in _cluster_specs():
        for group, pod in _pod_templates(spec):
            volumes = {v["name"]: v for v in pod.get("volumes", [])}
            container = pod["containers"][0]
            mount = next((m for m in container.get("volumeMounts", []) if m["mountPath"] == "/shared"),
                         None)
            assert mount, f"{where}/{group}: nothing mounted at /shared"
            claim = volumes[mount["name"]]["persistentVolumeClaim"]["claimName"]
            assert "ReadWriteMany" in claims[claim]["spec"]["accessModes"], claim
            env = {e["name"]: e.get("value") for e in container.get("env", [])}
            assert re.fullmatch(r"http://mlflow(\.[\w.-]+)?:\d+", env.get("MLFLOW_TRACKING_URI", "")), \
                f"{where}/{group}: MLFLOW_TRACKING_URI={env.get('MLFLOW_TRACKING_URI')!r}"


def test_rayjob_submits_as_a_kubernetes_job_and_shuts_the_cluster_down():
    jobs = _kind("RayJob")
    assert jobs
    for job in jobs:
        spec = job["spec"]
        assert isinstance(spec["entrypoint"], str) and spec["entrypoint"].strip()
        assert spec["submissionMode"] == "K8sJobMode"
        assert "rayClusterSpec" in spec or "clusterSelector" in spec
        if "rayClusterSpec" in spec:  # the TTL only applies when the job owns its cluster
            assert spec["shutdownAfterJobFinishes"] is True
            assert isinstance(spec["ttlSecondsAfterFinished"], int) and spec["ttlSecondsAfterFinished"] >= 0


def test_rayjob_runtime_env_sets_env_vars_only():
    for job in _kind("RayJob"):
        runtime_env = yaml.safe_load(job["spec"]["runtimeEnvYAML"])
        assert set(runtime_env) == {"env_vars"}, "dependencies are baked into the image"
        assert all(isinstance(v, str) for v in runtime_env["env_vars"].values())


def test_rayjob_entrypoint_runs_the_component_sweep_on_shared_storage():
    for job in _kind("RayJob"):
        argv = shlex.split(job["spec"]["entrypoint"])
        assert argv[:3] == ["python", "jobs/sweep.py", "tune_spaces/components.yaml"], argv
        storage = argv[argv.index("--storage") + 1]
        assert storage.startswith(("/shared/", "s3://")), storage
        mlflow = argv[argv.index("--mlflow-uri") + 1]
        assert re.fullmatch(r"http://mlflow(\.[\w.-]+)?:\d+", mlflow), mlflow


# --------------------------------------------------------------------------- CLI commands

def test_docker_files_contain_the_expected_cli_commands():
    wheres = {where for where, _ in _docker_commands()}
    assert {"compose.yaml:mlflow", "kuberay:RayJob/occprophet-components", "Dockerfile:CMD",
            "README.md"} <= wheres, wheres


@pytest.mark.parametrize("where,argv", _collected_commands())
def test_docker_command_parses_with_the_real_cli(where, argv):
    if where is None:
        raise argv
    cli_argv = _cli_argv(where, argv)
    stderr = io.StringIO()
    try:
        with contextlib.redirect_stderr(stderr):
            _strict_parser().parse_args(cli_argv)
    except SystemExit:
        pytest.fail(f"{where}: `{shlex.join(argv)}` is rejected by the CLI:\n{stderr.getvalue()}")


@pytest.mark.parametrize("where,argv", _collected_commands())
def test_repo_paths_in_docker_commands_exist(where, argv):
    if where is None:
        raise argv
    _cli_argv(where, argv)
    for tok in argv:
        if re.fullmatch(r"(jobs|tune_spaces)/[\w./-]+", tok):
            assert (REPO / tok).exists(), f"{where}: {tok} is not in the repository"
