"""docker/compose.yaml against the real CLI: no Docker engine runs here.

The compose file is parsed with a small parser for the YAML subset it is written in
(PyYAML is not a dependency), checked for what `docker compose up --scale
sim-worker=8` needs, and every command and healthcheck it runs is run for real on
127.0.0.1: router, map, policy and a worker from their compose commands, then each
healthcheck command must succeed (and the map's must fail while no map runs).
"""
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time

import pytest

from classmap.services.cli import SUBCOMMANDS, build_parser
from classmap.services.up import free_endpoint
from waiting import wait_until

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
COMPOSE = os.path.join(ROOT, "docker", "compose.yaml")
CORE_SERVICES = ("router", "context-map", "policy", "sim-worker")


# ------------------------------------------------------------------ a YAML-subset parser
def _scalar(text: str):
    text = text.strip()
    if not text:
        return None
    if text[0] in "[{\"":
        return json.loads(text)  # flow collections and double-quoted strings: JSON-compatible here
    if text in ("true", "false"):
        return text == "true"
    if re.fullmatch(r"-?\d+", text):
        return int(text)
    return text


def _strip_comment(line: str) -> str:
    out, quoted = [], False
    for i, ch in enumerate(line):
        if ch == '"' and (i == 0 or line[i - 1] != "\\"):
            quoted = not quoted
        if ch == "#" and not quoted and (i == 0 or line[i - 1] == " "):
            break
        out.append(ch)
    return "".join(out).rstrip()


def parse_yaml_subset(text: str):
    """Block mappings and sequences, plain/double-quoted scalars, JSON-style flow values.

    Raises ValueError on anything else (anchors, multi-line scalars, tabs), so the
    compose file cannot drift outside what this test understands.
    """
    lines = []
    for n, raw in enumerate(text.splitlines(), 1):
        if "\t" in raw:
            raise ValueError(f"line {n}: tab")
        line = _strip_comment(raw)
        if line.strip():
            if re.search(r"(^|\s)[&*]\w|<<:|^\s*[|>]|:\s*[|>]\s*$", line):
                raise ValueError(f"line {n}: outside the supported subset: {raw!r}")
            lines.append((len(line) - len(line.lstrip(" ")), line.strip(), n))

    def block(i, indent):
        if lines[i][1].startswith("- "):
            items = []
            while i < len(lines) and lines[i][0] == indent and lines[i][1].startswith("- "):
                rest = lines[i][1][2:]
                if re.match(r"^[\w.-]+:(\s|$)", rest):  # "- key: value" opens a mapping item
                    lines[i] = (indent + 2, rest, lines[i][2])
                    value, i = mapping(i, indent + 2)
                else:
                    value, i = _scalar(rest), i + 1
                items.append(value)
            return items, i
        return mapping(i, indent)

    def mapping(i, indent):
        out = {}
        while i < len(lines) and lines[i][0] == indent and not lines[i][1].startswith("- "):
            m = re.match(r'^("?)([\w.${}:/-]+)\1:(?:\s+(.*))?$', lines[i][1])
            if not m:
                raise ValueError(f"line {lines[i][2]}: not a mapping entry: {lines[i][1]!r}")
            key, rest = m.group(2), m.group(3)
            if key in out:
                raise ValueError(f"line {lines[i][2]}: duplicate key {key!r}")
            if rest:
                out[key], i = _scalar(rest), i + 1
            elif i + 1 < len(lines) and lines[i + 1][0] > indent:
                out[key], i = block(i + 1, lines[i + 1][0])
            elif i + 1 < len(lines) and lines[i + 1][0] == indent and lines[i + 1][1].startswith("- "):
                out[key], i = block(i + 1, indent)
            else:
                out[key], i = None, i + 1
        if i < len(lines) and lines[i][0] > indent:
            raise ValueError(f"line {lines[i][2]}: unexpected indentation")
        return out, i

    doc, i = block(0, 0)
    if i != len(lines):
        raise ValueError(f"line {lines[i][2]}: not parsed")
    return doc


def interpolate(value: str, env: dict) -> str:
    """Compose interpolation: ${VAR:-default}, ${VAR}, $$ -> $."""
    def sub(m):
        name, default = m.group(1), m.group(3)
        return env.get(name) or (default if default is not None else "")
    value = re.sub(r"\$\{(\w+)(:-([^}]*))?\}", sub, value)
    return value.replace("$$", "$")


@pytest.fixture(scope="module")
def compose():
    with open(COMPOSE) as f:
        return parse_yaml_subset(f.read())


def test_the_parser_refuses_what_it_does_not_understand():
    assert parse_yaml_subset("a:\n  b: [1, 2]\n  c:\n    - x\n    - k: v\n      j: 2\n") == \
        {"a": {"b": [1, 2], "c": ["x", {"k": "v", "j": 2}]}}
    for bad in ("a: &x 1\n", "a:\n  <<: *x\n", "a: |\n  text\n", "a: 1\na: 2\n", "a:\n\tb: 1\n"):
        with pytest.raises(ValueError):
            parse_yaml_subset(bad)


# ------------------------------------------------------------------ structure
def test_compose_has_the_services_healthchecks_and_healthy_dependencies(compose):
    services = compose["services"]
    assert set(CORE_SERVICES) <= set(services)
    for name, svc in services.items():
        assert "container_name" not in svc, f"{name}: a container name forbids --scale"
        assert "healthcheck" in svc and svc["healthcheck"]["test"][0] in ("CMD", "CMD-SHELL"), name
        for dep, spec in (svc.get("depends_on") or {}).items():
            assert dep in services, f"{name} depends on unknown {dep}"
            assert spec["condition"] == "service_healthy", f"{name} -> {dep}"
            assert "healthcheck" in services[dep]
        for vol in svc.get("volumes") or []:
            source = vol.split(":")[0]
            assert source in compose["volumes"], f"{name}: volume {source} is not declared"
        if name != "router":
            assert "ports" not in svc, f"{name}: a fixed host port forbids --scale"
    # The router's host port is configurable; the checkpoints live in a named volume.
    assert services["router"]["ports"] == ["${CLASSMAP_ROUTER_PORT:-7447}:7447"]
    for name in ("context-map", "policy"):
        assert any(v.startswith("checkpoints:") for v in services[name]["volumes"])
    # The GPU map is optional (a profile) and reserves an NVIDIA device.
    gpu = services["context-map-gpu"]
    assert gpu["profiles"] == ["gpu"] and gpu["build"]["dockerfile"] == "docker/Dockerfile.gpu"
    device = gpu["deploy"]["resources"]["reservations"]["devices"][0]
    assert device["driver"] == "nvidia" and "gpu" in device["capabilities"]
    for name in CORE_SERVICES:
        assert "profiles" not in services[name], f"{name} must start without a profile"
    # The map services may be either one (required: false), the router is always required.
    for name in ("policy", "sim-worker"):
        deps = services[name]["depends_on"]
        assert deps["router"].get("required", True) is True
        assert deps["context-map"]["required"] is False and deps["context-map-gpu"]["required"] is False


def test_every_variable_has_a_default(compose):
    with open(COMPOSE) as f:
        text = f.read()
    plain = re.findall(r"\$\{(\w+)\}", text)
    assert not plain, f"variables without a default: {plain}"
    assert set(re.findall(r"\$\{(\w+):-", text)) >= {"CLASSMAP_MAP", "CLASSMAP_ROUTER_PORT", "CLASSMAP_ENVS"}


def test_dockerfiles_install_the_package_on_the_stated_bases():
    with open(os.path.join(ROOT, "docker", "Dockerfile")) as f:
        cpu = f.read()
    with open(os.path.join(ROOT, "docker", "Dockerfile.gpu")) as f:
        gpu = f.read()
    assert re.search(r"^FROM python:3\.11-slim\b", cpu, re.M)
    assert re.search(r"^FROM nvidia/cuda:[\w.]+-runtime-", gpu, re.M)
    for text in (cpu, gpu):
        assert re.search(r"^RUN pip install \.", text, re.M)
        # every folder of the distribution (pyproject's package-dir) is copied in
        for folder in ("core", "schemas", "services", "sim_worker", "bench"):
            assert re.search(rf"^COPY {folder} {folder}$", text, re.M), folder
    assert "is_cuda_available" in gpu


@pytest.mark.skipif(shutil.which("docker") is None, reason="no docker CLI")
def test_docker_compose_config_accepts_the_file():
    probe = subprocess.run(["docker", "compose", "version"], capture_output=True, text=True)
    if probe.returncode != 0:
        pytest.skip(f"docker CLI without the compose plugin: {probe.stderr.strip()[:120]}")
    r = subprocess.run(["docker", "compose", "-f", COMPOSE, "--profile", "gpu", "config", "--quiet"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def _argv(entry, env):
    return [interpolate(a, env) for a in entry]


def _shell_argv(script: str, env: dict) -> list[str]:
    """The argv a shell command line gives `classmap` (the shell itself expands it)."""
    script = script.replace("exec classmap", "classmap", 1).split("|")[0]
    script = script.replace("classmap", "printf '%s\\n' classmap", 1)
    out = subprocess.run(["sh", "-c", script], env=dict(os.environ, **env), capture_output=True,
                         text=True, check=True).stdout
    return out.splitlines()


def test_every_classmap_command_parses_with_our_cli(compose):
    for name, svc in compose["services"].items():
        env = {k: interpolate(str(v), {}) for k, v in (svc.get("environment") or {}).items()}
        for entry in (svc["command"], svc["healthcheck"]["test"]):
            argv = _argv(entry, {})
            if argv[0] == "CMD":
                argv = argv[1:]
            elif argv[0] == "CMD-SHELL":
                argv = _shell_argv(argv[1], env)
            elif argv[:2] == ["sh", "-c"]:
                argv = _shell_argv(argv[2], env)
            assert argv[0] == "classmap" and argv[1] in SUBCOMMANDS, (name, argv)
            assert not any("$" in a for a in argv), (name, argv)
            build_parser(only=argv[1]).parse_args(argv[1:])  # SystemExit on an unknown option


# ------------------------------------------------------------------ the commands, run for real
def _local(text: str, endpoint: str, ckpt: str) -> str:
    for ep in ("tcp/0.0.0.0:7447", "tcp/127.0.0.1:7447", "tcp/router:7447"):
        text = text.replace(ep, endpoint)
    return text.replace("/var/lib/classmap/checkpoints", ckpt)


def _run_shell_or_argv(entry, env, endpoint, ckpt, **kw):
    argv = [_local(a, endpoint, ckpt) for a in _argv(entry, env)]
    if argv[0] == "CMD-SHELL":
        argv = ["sh", "-c", argv[1]]
    elif argv[0] == "CMD":
        argv = argv[1:]
    return argv


def test_compose_commands_and_healthchecks_work_when_run_directly(compose, tmp_path):
    services = compose["services"]
    endpoint = free_endpoint()
    ckpt = str(tmp_path / "checkpoints")
    bin_dir = os.path.dirname(sys.executable)  # the venv's `classmap` script
    assert os.path.exists(os.path.join(bin_dir, "classmap"))
    base_env = dict(os.environ, PATH=bin_dir + os.pathsep + os.environ.get("PATH", ""),
                    PYTHONUNBUFFERED="1")
    compose_env = {"CLASSMAP_ENVS": "1", "CLASSMAP_MAP": "dock"}  # config through the environment
    procs = []

    def start(name):
        svc = services[name]
        env = dict(base_env)
        for k, v in (svc.get("environment") or {}).items():
            env[k] = interpolate(str(v), compose_env)
        argv = _run_shell_or_argv(svc["command"], compose_env, endpoint, ckpt)
        log = open(tmp_path / f"{name}.log", "wb")
        procs.append(subprocess.Popen(argv, env=env, stdout=log, stderr=subprocess.STDOUT,
                                      start_new_session=True))
        return procs[-1]

    def healthcheck(name):
        svc = services[name]
        env = dict(base_env)
        for k, v in (svc.get("environment") or {}).items():
            env[k] = interpolate(str(v), compose_env)
        argv = _run_shell_or_argv(svc["healthcheck"]["test"], compose_env, endpoint, ckpt)
        return subprocess.run(argv, env=env, capture_output=True, text=True, timeout=60)

    def wait_healthy(name, timeout=90):
        deadline = time.monotonic() + timeout
        while True:
            r = healthcheck(name)
            if r.returncode == 0 or time.monotonic() > deadline:
                return r
            time.sleep(0.5)

    try:
        start("router")
        r = wait_healthy("router")
        assert r.returncode == 0, r.stdout + r.stderr
        r = healthcheck("context-map")  # no map yet: the map's healthcheck must fail
        assert r.returncode != 0, r.stdout
        start("context-map")
        r = wait_healthy("context-map")
        assert r.returncode == 0 and "service: map" in r.stdout, r.stdout + r.stderr
        start("policy")
        r = wait_healthy("policy")
        assert r.returncode == 0 and "service: policy" in r.stdout, r.stdout + r.stderr
        worker = start("sim-worker")
        r = wait_healthy("sim-worker")
        assert r.returncode == 0, (r.stdout + r.stderr)[-2000:]
        assert worker.poll() is None
        # The policy has a policy to checkpoint once it has the map (health says ready); the
        # class policy can take longer to get there than the worker takes to be healthy.
        wait_until(lambda: "ready: True" in healthcheck("policy").stdout, 90, "the policy's first map")
        # SIGTERM (compose's stop signal) stops each service cleanly; the map leaves its checkpoint.
        for proc in reversed(procs):
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(30) == 0
        assert os.path.exists(os.path.join(ckpt, "dock.map.ckpt"))
        assert os.path.exists(os.path.join(ckpt, "dock.policy.policy.ckpt"))
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait(10)
