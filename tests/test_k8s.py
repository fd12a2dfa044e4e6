"""deploy/k8s and deploy/kustomization.yaml: every manifest validates against the Kubernetes schemas, the
kustomization names files that exist, every config and secret a pod mounts is generated, and the commands
parse as the CLIs read them."""

import shlex
from pathlib import Path

import kubernetes_validate
import yaml

from simworker.cli import build_parser as simworker_parser
from simworker.cpus import cgroup_cpu_limit
from trainer.cli import build_parser as trainer_parser
from trainer.training.config import load_config

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
K8S_VERSION = "1.35.0"


def documents():
    docs = []
    for f in sorted((DEPLOY / "k8s").glob("*.yaml")):
        docs += [d for d in yaml.safe_load_all(f.read_text()) if d]
    return docs


def by_kind(kind):
    return {d["metadata"]["name"]: d for d in documents() if d["kind"] == kind}


def container(name_kind, name):
    return by_kind(name_kind)[name]["spec"]["template"]["spec"]["containers"][0]


def test_every_manifest_validates_against_the_kubernetes_schemas():
    docs = documents()
    assert {d["kind"] for d in docs} == {"Namespace", "Deployment", "Service", "Job", "PersistentVolumeClaim"}
    for d in docs:
        kubernetes_validate.validate(d, K8S_VERSION, strict=True)  # raises on any unknown or wrong field


def test_the_kustomization_generates_what_the_pods_mount():
    k = yaml.safe_load((DEPLOY / "kustomization.yaml").read_text())
    for r in k["resources"]:
        assert (DEPLOY / r).is_file(), r
    assert sorted(k["resources"]) == sorted(f"k8s/{f.name}" for f in (DEPLOY / "k8s").glob("*.yaml"))
    generated = {}
    for g in k["configMapGenerator"] + k["secretGenerator"]:
        generated[g["name"]] = {Path(f).name for f in g["files"]}
    for f in k["configMapGenerator"][0]["files"]:
        assert (DEPLOY / f).is_file(), f  # the config files are deploy/zenoh's own
    # the secrets are what deploy/make-secrets.sh writes, in the folder git ignores
    secret_files = k["secretGenerator"][0]["files"]
    assert {Path(f).parent.as_posix() for f in secret_files} == {"secrets"}
    assert "/deploy/secrets/" in (DEPLOY.parent / ".gitignore").read_text().split()
    script = (DEPLOY / "make-secrets.sh").read_text()
    assert {Path(f).name for f in secret_files} == {"zenoh-credentials.txt", "worker-password", "trainer-password",
                                                     "observer-password"} and "$user-password" in script
    for kind in ("Deployment", "Job"):
        for name, d in by_kind(kind).items():
            for v in d["spec"]["template"]["spec"]["volumes"]:
                src = v.get("configMap") or v.get("secret")
                if src is None:
                    continue
                ref = src.get("name") or src.get("secretName")
                assert ref in generated, (name, ref)
                assert {i["key"] for i in src["items"]} <= generated[ref], (name, ref)


def test_workers_get_whole_cpus_and_procs_0_sees_the_quota(tmp_path):
    w = container("Deployment", "deepsimho-simworker")
    req, lim = w["resources"]["requests"]["cpu"], w["resources"]["limits"]["cpu"]
    assert req == lim and float(lim).is_integer()  # guaranteed whole CPUs: one worker process each
    # the kubelet writes the pod's CPU limit as the cgroup's cpu.max (100 ms period): --procs 0 reads it
    (tmp_path / "cpu.max").write_text(f"{int(float(lim) * 100_000)} 100000\n")
    assert cgroup_cpu_limit(tmp_path) == int(float(lim))
    args = simworker_parser().parse_args(w["command"][1:])
    assert args.procs == 0 and args.connect == ["tcp/deepsimho-router:7447"]
    assert args.zenoh_config == "/etc/zenoh/client-secure.json5"
    env = {e["name"]: e["value"] for e in w["env"]}
    assert env["DEEPSIMHO_ZENOH_USER"] == "worker" and env["DEEPSIMHO_ZENOH_PASSWORD_FILE"] == "/run/secrets/worker-password"
    spread = by_kind("Deployment")["deepsimho-simworker"]["spec"]["template"]["spec"]["topologySpreadConstraints"]
    assert spread[0]["topologyKey"] == "kubernetes.io/hostname"


def test_the_router_service_and_the_trainer_job():
    svc = by_kind("Service")["deepsimho-router"]
    router = by_kind("Deployment")["deepsimho-router"]
    assert svc["spec"]["selector"] == router["spec"]["selector"]["matchLabels"]
    assert svc["spec"]["ports"][0]["port"] == 7447
    r = container("Deployment", "deepsimho-router")
    assert r["image"] == yaml.safe_load((DEPLOY.parent / "docker-compose.yml").read_text())["services"]["router"]["image"]
    assert r["args"] == ["--config", "/etc/zenoh/router-secure.json5"]
    assert "/run/secrets/zenoh-credentials.txt" in (DEPLOY / "zenoh" / "router-secure.json5").read_text()
    t = container("Job", "deepsimho-trainer")
    assert t["resources"]["limits"]["nvidia.com/gpu"] == 1
    env = {e["name"]: e["value"] for e in t["env"]}
    assert env["DEEPSIMHO_ZENOH_USER"] == "trainer"
    sh, flag, script = t["command"]
    synth, train = (shlex.split(part) for part in script.split("&&"))
    s = trainer_parser().parse_args(synth[1:])
    assert s.connect == ["tcp/deepsimho-router:7447"]
    a = trainer_parser().parse_args(train[2:])
    cfg = load_config(a.config, a.overrides)
    assert cfg.train.device == "cuda" and cfg.data.root == s.out and cfg.pool.connect == s.connect
    assert cfg.pool.zenoh_config == "/etc/zenoh/client-secure.json5"
