"""docker-compose.yml (and its secure override) validate, and every service's command works when started
as a local process with the same arguments (no Docker engine runs here: the router is a Python Zenoh
router session loaded from the same config file, hosts and container paths are mapped to local ones)."""

import fnmatch
import importlib
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
import zenoh

from simworker.transport import free_loopback_endpoint

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "docker-compose.yml"
SECURE = ROOT / "deploy" / "compose.secure.yml"
pytestmark = pytest.mark.timeout(600)


def services(*files):
    merged = {}
    for f in files:
        for name, svc in yaml.safe_load(f.read_text())["services"].items():
            merged.setdefault(name, {}).update(svc)
    return merged


@pytest.mark.parametrize("files", [[COMPOSE], [COMPOSE, SECURE]], ids=["plain", "secure"])
def test_compose_files_validate(files):
    exe = shutil.which("docker-compose")
    if exe is None:
        pytest.skip("docker-compose is not installed (.ci/run installs Debian's package)")
    base = [exe] + [a for f in files for a in ("-f", str(f))]
    p = subprocess.run(base + ["config", "--profiles"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    profiles = p.stdout.split()
    assert "gpu" in profiles
    for profile in [None, *profiles]:  # every file with every profile
        args = base + (["--profile", profile] if profile else []) + ["config", "--quiet"]
        p = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert p.returncode == 0, (profile, p.stderr)
    svc = services(*files)
    assert set(svc) == {"router", "simworker", "trainer", "trainer-gpu"}
    assert svc["router"]["image"].startswith("eclipse/zenoh:1.")  # pinned
    for name in ("simworker", "trainer", "trainer-gpu"):
        assert ":" in svc[name]["image"] and not svc[name]["image"].endswith(":latest")
    # the router is reachable from this machine only unless the line is changed (deploy/README.md)
    assert svc["router"]["ports"] == ["127.0.0.1:7447:7447"]
    # the results land beside the compose file: /checkpoints is a bind mount of ./out/compose
    for name in ("trainer", "trainer-gpu"):
        assert "./out/compose:/checkpoints" in yaml.safe_load(COMPOSE.read_text())["services"][name]["volumes"]
    assert "out/compose/" in (ROOT / "deploy" / "README.md").read_text()
    assert "docker compose up --build --exit-code-from trainer" in (ROOT / "deploy" / "README.md").read_text()


def dockerfile(path: Path) -> list[tuple[str, str]]:
    """A Dockerfile's instructions as (INSTRUCTION, arguments), continuation lines joined."""
    out = []
    for line in re.sub(r"\\\n", " ", path.read_text()).splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            instr, _, rest = line.partition(" ")
            out.append((instr.upper(), rest.strip()))
    return out


DOCKERFILES = sorted((ROOT / "deploy").glob("*Dockerfile*"))


def _argv(instr_args: str) -> list[str]:
    """The program and arguments of an exec-form CMD; through ``sh -c "exec ..."`` with each
    ``${VAR:-default}`` at its default."""
    argv = json.loads(instr_args)
    if argv[:2] == ["sh", "-c"]:
        script = re.sub(r"\$\{\w+:-([^}]*)\}", r"\1", argv[2])
        argv = shlex.split(script)
        if argv[0] == "exec":
            argv = argv[1:]
    return argv


@pytest.mark.parametrize("path", DOCKERFILES, ids=lambda p: p.name)
def test_the_images_default_commands_name_what_the_image_has(path):
    """CMD/ENTRYPOINT run a console script of pyproject.toml (whose module and function exist) or a file
    the image copies from the repository, with arguments its parser accepts; every COPY source exists and
    is in the build context (not in .dockerignore)."""
    from simworker.cli import build_parser as worker_parser
    from trainer.cli import build_parser as trainer_parser

    meta = pytest.importorskip("tomllib").loads((ROOT / "pyproject.toml").read_text())  # Python 3.11+
    scripts = meta["project"]["scripts"]
    parsers = {"trainer": trainer_parser, "simworker": worker_parser}
    assert set(parsers) == set(scripts)
    steps = dockerfile(path)
    copied = []
    for instr, args in steps:
        if instr == "COPY":
            *sources, _ = args.split()
            copied += sources
    ignored = [ln.strip().rstrip("/") for ln in (ROOT / ".dockerignore").read_text().splitlines()
               if ln.strip() and not ln.startswith("#")]
    for src in copied:
        assert (ROOT / src).exists(), f"{path.name}: COPY {src}: no such file"
        assert not any(fnmatch.fnmatch(src, pat) or src.startswith(pat + "/") for pat in ignored), src
    commands = [(instr, args) for instr, args in steps if instr in ("CMD", "ENTRYPOINT")]
    assert [instr for instr, _ in commands] == ["CMD"]
    argv = _argv(commands[0][1])
    if argv[0] in scripts:
        module, func = scripts[argv[0]].split(":")
        assert hasattr(importlib.import_module(module), func)
        parsers[argv[0]]().parse_args(argv[1:])  # exits (a failure here) on an option it does not know
    else:
        in_image = any(argv[0] == src or argv[0].startswith(src.rstrip("/") + "/") for src in copied)
        assert in_image and (ROOT / argv[0]).is_file(), f"{path.name}: CMD runs {argv[0]}, not in the image"
    if path.name == "trainer.Dockerfile":  # by default the image runs the demo, as the compose file does
        assert json.loads(commands[0][1]) == yaml.safe_load(COMPOSE.read_text())["services"]["trainer"]["command"]


@pytest.mark.parametrize("path", DOCKERFILES, ids=lambda p: p.name)
def test_dependencies_install_before_the_source_is_copied(path):
    """A code edit invalidates only the layers after the source's COPY: the dependencies (from
    pyproject.toml alone) are installed before it, and the package after it with --no-deps."""
    steps = dockerfile(path)
    first_source = min(i for i, (instr, args) in enumerate(steps) if instr == "COPY" and args.split()[0] in
                       ("protocol", "simworker", "trainer", "trainer/__init__.py"))
    deps = [i for i, (instr, args) in enumerate(steps) if instr == "RUN" and "pip install -r" in args]
    assert len(deps) == 1 and deps[0] < first_source
    assert all(args.split()[0] in ("pyproject.toml", "deploy/requirements.py")
               for instr, args in steps[:deps[0]] if instr == "COPY")
    package = [i for i, (instr, args) in enumerate(steps) if instr == "RUN" and "pip install --no-deps" in args]
    assert len(package) == 1 and package[0] > first_source
    assert not [args for instr, args in steps if instr == "RUN" and re.search(r'pip install (\.|"\.)', args)]


def test_the_requirements_are_pyproject_s():
    meta = pytest.importorskip("tomllib").loads((ROOT / "pyproject.toml").read_text())  # Python 3.11+
    script = [sys.executable, str(ROOT / "deploy" / "requirements.py")]
    worker = subprocess.run(script, capture_output=True, text=True, check=True).stdout.splitlines()
    assert worker == meta["build-system"]["requires"] + meta["project"]["dependencies"]
    assert not [r for r in worker if r.startswith(("torch", "torchvision"))]  # the worker image has no torch
    trainer = subprocess.run(script + ["trainer"], capture_output=True, text=True, check=True)
    trainer = trainer.stdout.splitlines()
    assert trainer == worker + meta["project"]["optional-dependencies"]["trainer"]
    assert "requirements.py trainer" in (ROOT / "deploy" / "trainer.Dockerfile").read_text()
    assert "requirements.py >" in (ROOT / "deploy" / "worker.Dockerfile").read_text()  # no extra: no torch
    bad = subprocess.run(script + ["nope"], capture_output=True, text=True)
    assert bad.returncode != 0 and "no extra 'nope'" in bad.stderr


def test_the_build_context_leaves_out_local_state():
    ignored = {ln.strip() for ln in (ROOT / ".dockerignore").read_text().splitlines()}
    assert {".venv/", "out/", ".git/", "**/__pycache__/", "**/*.pyc", "deploy/certs/",
            "deploy/credentials.txt", "deploy/secrets/"} <= ignored


def _gpu_devices(service: dict) -> list[dict]:
    return service.get("deploy", {}).get("resources", {}).get("reservations", {}).get("devices", [])


@pytest.mark.parametrize("files", [[COMPOSE], [COMPOSE, SECURE]], ids=["plain", "secure"])
def test_the_gpu_profile_adds_a_trainer_on_the_gpu_and_nothing_else(files):
    """`docker compose --profile gpu up` adds trainer-gpu (one GPU reserved, train.device=cuda); the workers
    reserve no GPU, and a plain `docker compose up` does not start it."""
    exe = shutil.which("docker-compose")
    if exe is None:
        pytest.skip("docker-compose is not installed (.ci/run installs Debian's package)")
    base = [exe] + [a for f in files for a in ("-f", str(f))]

    def compose(*args):
        p = subprocess.run(base + list(args), cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert p.returncode == 0, p.stderr
        return p.stdout

    assert compose("config", "--profiles").split() == ["gpu"]
    resolved = yaml.safe_load(compose("--profile", "gpu", "config"))["services"]
    default = {n for n, v in yaml.safe_load(compose("config"))["services"].items() if not v.get("profiles")}
    assert default == {"router", "simworker", "trainer"}  # what a plain `up` starts
    gpu = resolved["trainer-gpu"]
    assert gpu["profiles"] == ["gpu"]
    devices = _gpu_devices(gpu)
    assert len(devices) == 1 and devices[0]["driver"] == "nvidia" and "gpu" in devices[0]["capabilities"]
    assert devices[0].get("count") in (1, "all")
    for name in ("router", "simworker", "trainer"):
        assert _gpu_devices(resolved[name]) == [] and "runtime" not in resolved[name]
    assert gpu["depends_on"]["simworker"]["condition"] == "service_healthy"

    # The command: a synthetic data set through the workers, then training with train.device=cuda; both
    # parse, and the overrides are configuration keys with valid values.
    from trainer.cli import build_parser
    from trainer.training.config import load_config

    sh, flag, script = gpu["command"]
    assert (sh, flag) == ("sh", "-c")
    synth, train = (shlex.split(part) for part in script.split("&&"))
    assert synth[:2] == ["trainer", "synth"] and train[:3] == ["exec", "trainer", "train"]
    router = resolved["simworker"]["command"][3]  # the endpoint the workers are behind
    zenoh_config = "/etc/zenoh/client-tls.json5" if SECURE in files else None
    s = build_parser().parse_args(synth[1:])
    assert s.connect == [router] and s.zenoh_config == zenoh_config
    t = build_parser().parse_args(train[2:])
    cfg = load_config(t.config, t.overrides)
    assert cfg.train.device == "cuda" and cfg.data.root == s.out and cfg.model.image_size == s.image_size
    assert cfg.pool.connect == [router] and cfg.pool.zenoh_config == zenoh_config


def router_session(config_file: Path, endpoint: str, replace: dict[str, str]):
    """The router service: the same config file, with its paths and listen endpoint made local."""
    text = config_file.read_text()
    for old, new in replace.items():
        text = text.replace(old, new)
    cfg = zenoh.Config.from_json5(text)
    cfg.insert_json5("listen/endpoints", f'["{endpoint}"]')
    return zenoh.open(cfg)


def localise(cmd: list[str], mapping: dict[str, str]) -> list[str]:
    out = []
    for a in cmd:
        for old, new in mapping.items():
            a = a.replace(old, new)
        out.append(a)
    return out


def run_services(svc: dict, endpoint: str, mapping: dict[str, str], tmp_path: Path):
    """The trainer service's demo (trainer demo: grasps simulated, predictions of them refined) through the
    worker service; the secure variant has a label cache of its own, so its labels come through the TLS
    workers."""
    # The decomposition cache is the test session's (the compose volume shared by worker and trainer):
    # CoACD runs once per object in the session, not once per test.
    base_env = dict(os.environ, DEEPSIMHO_DEMO_GRASPS="12", DEEPSIMHO_DEMO_REFINE_BUDGET="4",
                    DEEPSIMHO_LOG_LEVEL="WARNING")

    def env_of(name):  # the service's environment (its user and password file), made local
        return {**base_env, **{k: localise([str(v)], mapping)[0] for k, v in svc[name].get("environment", {}).items()}}

    env = env_of("simworker")
    worker = subprocess.Popen([sys.executable, "-m", *localise(svc["simworker"]["command"], mapping)], env=env)
    try:
        health = localise(svc["simworker"]["healthcheck"]["test"][1:], mapping)
        for _ in range(60):
            p = subprocess.run([sys.executable, "-m", *health], capture_output=True, text=True, env=env, timeout=60)
            if p.returncode == 0:
                break
        assert p.returncode == 0, p.stdout + p.stderr
        assert "workers answering on this host" in p.stdout
        demo = subprocess.run([sys.executable, "-m", *localise(svc["trainer"]["command"], mapping)],
                              capture_output=True, text=True, env=env_of("trainer"), timeout=500)
        assert demo.returncode == 0, demo.stderr[-3000:]
        assert "SR (%)" in demo.stdout
        out = Path(mapping["/checkpoints"]) / "demo"
        assert (out / "metrics.json").is_file() and (out / "predictions.npz").is_file()
        # the predictions refined, the table before and after, and what the full benchmark found
        assert "simulations per sample" in demo.stdout and "surrogate default screened" in demo.stdout
        assert "the full benchmark" in demo.stderr and "[4/4]" in demo.stderr
        assert (out / "refined.json").is_file() and (out / "refined.npz").is_file()
    finally:
        worker.terminate()
        assert worker.wait(60) == 0


@pytest.fixture(scope="module")
def volumes(tmp_path_factory):
    """The compose project's named volumes. Both variants of one project share them, as `docker compose
    up` does: the secure run finds the plain run's files (the demo writes them again) and, with its own
    label cache, simulates through the TLS workers."""
    root = tmp_path_factory.mktemp("compose-volumes")
    return {"/data": str(root / "data"), "/checkpoints": str(root / "checkpoints")}


def test_plain_services_run_as_local_processes(tmp_path, volumes):
    svc = services(COMPOSE)
    assert svc["router"]["command"] == ["--config", "/etc/zenoh/router.json5"]
    ep = free_loopback_endpoint()
    router = router_session(ROOT / "deploy" / "zenoh" / "router.json5", ep, {})
    try:
        mapping = {"tcp/router:7447": ep, **volumes, "/labels": str(tmp_path / "labels")}
        run_services(svc, ep, mapping, tmp_path)
    finally:
        router.close()


def test_secure_services_run_as_local_processes(tmp_path, volumes):
    svc = services(COMPOSE, SECURE)
    certs = tmp_path / "certs"
    subprocess.run([str(ROOT / "deploy" / "make-certs.sh"), str(certs), "localhost"], check=True, capture_output=True)
    secrets = tmp_path / "secrets"  # what DEEPSIMHO_SECRETS names: the passwords of each role
    subprocess.run([str(ROOT / "deploy" / "make-secrets.sh"), str(secrets)], check=True, capture_output=True)
    port = free_loopback_endpoint().rsplit(":", 1)[1]
    ep = f"tls/localhost:{port}"
    router = router_session(ROOT / "deploy" / "zenoh" / "router-tls.json5", ep,
                            {"/run/secrets/zenoh-credentials.txt": str(secrets / "zenoh-credentials.txt"),
                             "/etc/zenoh/certs/": f"{certs}/"})
    client = tmp_path / "client-tls.json5"
    client.write_text((ROOT / "deploy" / "zenoh" / "client-tls.json5").read_text()
                      .replace("/etc/zenoh/certs/ca.pem", str(certs / "ca.pem")))
    try:
        mapping = {"tls/router:7447": ep, "/etc/zenoh/client-tls.json5": str(client), **volumes,
                   "/labels": str(tmp_path / "labels"), "/run/secrets/": f"{secrets}/"}
        run_services(svc, ep, mapping, tmp_path)
    finally:
        router.close()
