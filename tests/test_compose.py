"""The container setup agrees with itself, with configs/compose.toml and with the CLI.

No Docker engine runs where these tests run, so nothing is built or started. What is checked:

- `docker-compose config` accepts docker-compose.yml (skipped, saying so, without the Debian
  package `docker-compose`);
- the topology, read both from `docker-compose config` and from the YAML file itself: the
  services; one network; every worker that configs/compose.toml names is a service that listens
  on that port; the coordinator runs a config that exists, after the capture step and the
  workers; the capture volume is mounted where compose.toml's [capture] files are, read-only in
  the coordinator; the results bind mount holds compose.toml's out_dir; every service builds
  the repository's Dockerfile;
- every command in docker-compose.yml is a valid `distmocap` command line, and `generate`
  writes the files the capture step and compose.toml expect;
- the Dockerfile (python:3.11-slim, package without the test extra, non-root, ENTRYPOINT
  distmocap, configs in the working folder) and what .dockerignore keeps out of the build;
- configs/compose.toml and configs/workers-local.toml load as run configs;
- the keys: a one-shot service makes a key pair per host into a volume that the workers and
  the coordinator mount read-only, and the paths the workers and compose.toml name are the ones
  it writes (its script is run for real where the tests run as root);
- the README section.
"""

from __future__ import annotations

import fnmatch
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from urllib.parse import urlsplit

import pytest
import yaml
from click.testing import CliRunner

from distmocap.cli import main

ROOT = Path(__file__).resolve().parents[1]
COMPOSE_FILE = ROOT / "docker-compose.yml"
DOCKERFILE = ROOT / "Dockerfile"
DOCKERIGNORE = ROOT / ".dockerignore"
COMPOSE_TOML = ROOT / "configs" / "compose.toml"
WORKERS_LOCAL = ROOT / "configs" / "workers-local.toml"
README = ROOT / "README.md"
SERVICES = {"capture", "keys", "worker1", "worker2", "worker3", "coordinator"}
CAPTURE_FILES = {"calibration", "centroids", "truth"}
NO_COMPOSE = ("docker-compose is not installed (Debian package `docker-compose`: "
              "apt-get install docker-compose), so `docker-compose config` cannot check "
              "docker-compose.yml here")


# --------------------------------------------------------------------------------------------
# reading the files
# --------------------------------------------------------------------------------------------


def docker_compose_config() -> subprocess.CompletedProcess:
    exe = shutil.which("docker-compose")
    if exe is None:
        pytest.skip(NO_COMPOSE)
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("COMPOSE_", "DISTMOCAP_", "DOCKER_"))}
    return subprocess.run([exe, "-f", str(COMPOSE_FILE), "config"], capture_output=True,
                          text=True, cwd=ROOT, env=env, timeout=120, check=False)


@pytest.fixture(scope="module")
def compose_config() -> dict:
    """docker-compose.yml as `docker-compose config` resolves it (interpolated, merged,
    paths absolute)."""
    p = docker_compose_config()
    assert p.returncode == 0, f"docker-compose config rejects docker-compose.yml:\n{p.stderr}"
    return yaml.safe_load(p.stdout)


@pytest.fixture(scope="module", params=["docker-compose config", "docker-compose.yml"])
def compose(request) -> dict:
    """The compose model, from `docker-compose config` and from the file itself (PyYAML
    resolves the anchors and merge keys), so that the topology is checked without
    docker-compose too."""
    if request.param == "docker-compose config":
        return request.getfixturevalue("compose_config")
    return yaml.safe_load(COMPOSE_FILE.read_text(encoding="utf-8"))


@pytest.fixture(scope="module")
def job_doc() -> dict:
    """configs/compose.toml as plain TOML (the topology checks do not need JobConfig)."""
    with open(COMPOSE_TOML, "rb") as f:
        return tomllib.load(f)


@dataclass(frozen=True)
class Mount:
    kind: str          # "volume" or "bind"
    source: str | None
    target: str
    read_only: bool


def mounts(service: dict) -> list[Mount]:
    """The volumes of a service, short ("src:dst[:mode]") or long syntax."""
    out = []
    for v in service.get("volumes", []):
        if isinstance(v, dict):
            out.append(Mount(v.get("type", "volume"), v.get("source"), v["target"],
                             bool(v.get("read_only", False))))
            continue
        parts = v.split(":")
        if len(parts) == 1:
            out.append(Mount("volume", None, parts[0], False))
            continue
        source, target = parts[0], parts[1]
        mode = parts[2].split(",") if len(parts) > 2 else []
        kind = "bind" if source.startswith((".", "/", "~")) else "volume"
        out.append(Mount(kind, source, target, "ro" in mode))
    return out


def argv_list(value) -> list[str]:
    if value is None:
        return []
    return shlex.split(value) if isinstance(value, str) else [str(v) for v in value]


def networks_of(service: dict) -> set[str]:
    nets = service.get("networks", {"default": None})
    return set(nets) if isinstance(nets, (list, dict)) else {nets}


def under(path: str, folder: str) -> bool:
    return PurePosixPath(folder) in PurePosixPath(path).parents


def shell_tokens(script: str) -> list[str]:
    lexer = shlex.shlex(script, posix=True, punctuation_chars=True)
    lexer.whitespace_split = True
    return list(lexer)


def distmocap_commands(service: dict) -> list[list[str]]:
    """Every distmocap command line a service runs (argv without the program name): its
    command with the image's ENTRYPOINT, or each `distmocap ...` of an `sh -c` script."""
    entrypoint = argv_list(service.get("entrypoint"))
    command = argv_list(service.get("command"))
    if not entrypoint:
        return [command]
    if entrypoint == ["distmocap"]:
        return [command]
    assert entrypoint in (["sh", "-c"], ["/bin/sh", "-c"]), entrypoint
    assert len(command) == 1, command
    found, current = [], None
    for token in shell_tokens(command[0]):
        if current is None:
            if token == "distmocap":
                current = []
        elif set(token) <= set(";&|()<>"):
            found.append(current)
            current = None
        else:
            current.append(token)
    if current is not None:
        found.append(current)
    return found


def option(argv: list[str], name: str) -> str:
    assert name in argv, f"{name} missing in {argv}"
    return argv[argv.index(name) + 1]


def dockerfile_instructions() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of the Dockerfile, continuation lines joined."""
    text = re.sub(r"\\\n", " ", DOCKERFILE.read_text(encoding="utf-8"))
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            word, _, rest = line.partition(" ")
            out.append((word.upper(), rest.strip()))
    return out


def dockerignored(path: str, patterns: list[str]) -> bool:
    """Whether .dockerignore `patterns` keep `path` (a repository-relative posix path) out of
    the build context: the last pattern that matches the path or one of its parent folders
    wins; `!` re-includes."""
    candidates = [path] + [str(p) for p in PurePosixPath(path).parents if str(p) != "."]
    excluded = False
    for raw in patterns:
        negate = raw.startswith("!")
        pattern = raw[1:] if negate else raw
        pattern = pattern.strip("/")
        forms = [pattern, pattern[3:]] if pattern.startswith("**/") else [pattern]
        if any(fnmatch.fnmatchcase(c, f) for c in candidates for f in forms):
            excluded = not negate
    return excluded


def dockerignore_patterns() -> list[str]:
    lines = DOCKERIGNORE.read_text(encoding="utf-8").splitlines()
    return [ln.strip() for ln in lines if ln.strip() and not ln.strip().startswith("#")]


def workers_in(doc: dict) -> list[dict]:
    workers = doc.get("runtime", {}).get("workers", [])
    assert workers, "no [[runtime.workers]]"
    return workers


# --------------------------------------------------------------------------------------------
# docker-compose config
# --------------------------------------------------------------------------------------------


def test_docker_compose_config_accepts_the_file(compose_config):
    assert set(compose_config["services"]) == SERVICES
    assert str(compose_config.get("version", "3")).startswith("3")
    p = subprocess.run([shutil.which("docker-compose"), "-f", str(COMPOSE_FILE), "config",
                        "--volumes"], capture_output=True, text=True, cwd=ROOT, timeout=120,
                       check=False)
    assert p.returncode == 0, p.stderr
    assert sorted(p.stdout.split()) == ["capture", "keys"]


def test_docker_compose_config_interpolates_the_coordinator_user(compose_config):
    # the default user id is the image's user (Dockerfile), who owns /data and /results
    user = compose_config["services"]["coordinator"]["user"]
    uid = re.search(r"--uid (\d+)", DOCKERFILE.read_text()).group(1)
    assert user == f"{uid}:{uid}"


# --------------------------------------------------------------------------------------------
# the topology (from docker-compose config and from the file)
# --------------------------------------------------------------------------------------------


def test_services_and_one_network(compose):
    services = compose["services"]
    assert set(services) == SERVICES
    nets = {name: networks_of(s) for name, s in services.items()}
    (network,) = set.union(*nets.values())
    assert all(n == {network} for n in nets.values()), nets
    assert network in compose.get("networks", {})


def test_every_service_builds_the_repository_dockerfile(compose):
    images = set()
    for name, service in compose["services"].items():
        build = service["build"]
        build = {"context": build} if isinstance(build, str) else build
        context = (ROOT / build["context"]).resolve()
        assert context == ROOT, (name, context)
        assert (context / build.get("dockerfile", "Dockerfile")).resolve() == DOCKERFILE
        images.add(service.get("image"))
    assert DOCKERFILE.is_file()
    assert len(images) == 1 and None not in images, images   # one image, built once, tagged


def test_workers_listen_where_compose_toml_points(compose, job_doc):
    services = compose["services"]
    workers = workers_in(job_doc)
    named = set()
    for w in workers:
        url = urlsplit(w["address"])
        assert url.scheme == "tcp", w
        host, port = url.hostname, url.port
        assert host in services, f"compose.toml names worker {host!r}: no such service"
        (argv,) = distmocap_commands(services[host])
        assert argv[0] == "worker", (host, argv)
        listen = urlsplit(option(argv, "--listen"))
        assert listen.scheme == "tcp" and listen.port == port, (host, argv)
        assert listen.hostname in ("0.0.0.0", "*", host), (host, argv)  # reachable from others
        if "expose" in services[host]:
            assert str(port) in [str(p) for p in services[host]["expose"]]
        named.add(host)
    runs_worker = {n for n, s in services.items()
                   if any(a and a[0] == "worker" for a in distmocap_commands(s))}
    assert runs_worker == named == {"worker1", "worker2", "worker3"}
    assert len({w.get("name", w["address"]) for w in workers}) == len(workers)


def test_coordinator_runs_compose_toml_after_capture_and_workers(compose, job_doc):
    coordinator = compose["services"]["coordinator"]
    (argv,) = distmocap_commands(coordinator)
    assert argv[0] == "run"
    config = option(argv, "--config")
    # the image's working folder holds configs/ as the repository does (Dockerfile)
    assert (ROOT / config).resolve() == COMPOSE_TOML
    depends = coordinator["depends_on"]
    conditions = ({n: "service_started" for n in depends} if isinstance(depends, list)
                  else {n: (d or {}).get("condition", "service_started")
                        for n, d in depends.items()})
    assert conditions.pop("capture") == "service_completed_successfully"
    assert conditions.pop("keys") == "service_completed_successfully"
    hosts = {urlsplit(w["address"]).hostname for w in workers_in(job_doc)}
    assert set(conditions) == hosts
    assert job_doc["run"]["mode"] == "distributed"
    rt = job_doc["runtime"]
    assert rt["transport"] == "tcp" and rt["host"] == "0.0.0.0"
    assert rt["advertise"] == "coordinator" and rt["advertise"] in compose["services"]
    assert rt["port_base"] > 0 and rt["batch_frames"] == 8


def test_capture_volume_is_where_compose_toml_reads(compose, job_doc):
    services = compose["services"]
    assert "capture" in compose.get("volumes", {})

    def volume_target(service, read_only):
        (m,) = [m for m in mounts(services[service]) if m.kind == "volume"
                and m.source == "capture"]
        assert m.read_only == read_only, (service, m)
        return m.target

    target = volume_target("capture", read_only=False)
    assert volume_target("coordinator", read_only=True) == target
    (argv,) = distmocap_commands(services["capture"])
    assert argv[0] == "generate"
    out = option(argv, "--out")
    assert under(out, target)
    capture = job_doc["capture"]
    assert set(capture) - {"rate_hz"} == CAPTURE_FILES
    for what in CAPTURE_FILES:
        path = capture[what]
        assert PurePosixPath(path).is_absolute(), (what, path)   # not relative to /app/configs
        assert str(PurePosixPath(path).parent) == out, (what, path, out)


def test_capture_step_skips_only_a_complete_capture(compose, job_doc):
    script = argv_list(compose["services"]["capture"]["command"])[0]
    tokens = shell_tokens(script)
    tested = {tokens[i + 1] for i, t in enumerate(tokens[:-1]) if t == "-f"}
    assert tested == {job_doc["capture"][what] for what in CAPTURE_FILES}
    sh = shutil.which("sh")
    if sh is not None:
        check = subprocess.run([sh, "-n", "-c", script], capture_output=True, text=True,
                               check=False)
        assert check.returncode == 0, check.stderr


def test_results_bind_mount_holds_out_dir(compose, job_doc):
    coordinator = compose["services"]["coordinator"]
    binds = [m for m in mounts(coordinator) if m.kind == "bind"]
    (results,) = binds
    assert not results.read_only
    assert (ROOT / results.source).resolve() == ROOT / "results"
    out_dir = job_doc["run"]["out_dir"]
    assert PurePosixPath(out_dir).is_absolute() and under(out_dir, results.target)
    # workers and the capture step write nothing to the host
    for name in SERVICES - {"coordinator"}:
        assert not [m for m in mounts(compose["services"][name]) if m.kind == "bind"], name


# --------------------------------------------------------------------------------------------
# the keys
# --------------------------------------------------------------------------------------------


def keys_made(compose) -> tuple:
    """(the keys volume's mount point in the keys service, the names `distmocap keys` makes)."""
    service = compose["services"]["keys"]
    (m,) = [m for m in mounts(service) if m.kind == "volume" and m.source == "keys"]
    assert not m.read_only
    script = argv_list(service["command"])[0]
    names = re.search(r"for name in ([\w ]+);", script).group(1).split()
    (argv,) = distmocap_commands(service)
    assert argv[0] == "keys" and option(argv, "--out") == m.target
    return m.target, names


def test_keys_service_makes_a_pair_per_host_and_the_others_mount_them_read_only(compose,
                                                                                job_doc):
    services = compose["services"]
    assert "keys" in compose.get("volumes", {})
    folder, names = keys_made(compose)
    workers = {urlsplit(w["address"]).hostname: w for w in workers_in(job_doc)}
    assert sorted(names) == sorted(["coordinator", *workers])

    def keys_mount(name):
        (m,) = [m for m in mounts(services[name]) if m.kind == "volume" and m.source == "keys"]
        assert m.read_only, name
        return m.target

    for host, w in workers.items():
        target = keys_mount(host)
        (argv,) = distmocap_commands(services[host])
        secret = PurePosixPath(option(argv, "--secret-key"))
        assert secret == PurePosixPath(target) / f"{host}.key_secret"
        assert PurePosixPath(option(argv, "--authorized")) == PurePosixPath(target) / "authorized"
        assert services[host]["depends_on"]["keys"]["condition"] == \
            "service_completed_successfully"
        assert PurePosixPath(w["public_key"]) == PurePosixPath(folder) / f"{host}.key"
    target = keys_mount("coordinator")
    assert PurePosixPath(job_doc["runtime"]["secret_key"]) == \
        PurePosixPath(target) / "coordinator.key_secret"
    assert target == folder  # one volume, one path: compose.toml's paths hold in every service
    assert "capture" not in [m.source for m in mounts(services["keys"])]


@pytest.mark.skipif(os.geteuid() != 0, reason="the keys script hands files to user ids: root")
def test_keys_script_writes_keys_the_run_reads(compose, tmp_path):
    from distmocap.runtime.keys import load_authorized, load_public, load_secret

    folder, names = keys_made(yaml.safe_load(COMPOSE_FILE.read_text(encoding="utf-8")))
    raw = argv_list(yaml.safe_load(COMPOSE_FILE.read_text())["services"]["keys"]["command"])[0]
    script = raw.replace("$$", "$").replace(folder, str(tmp_path))  # as compose hands it over
    env = {**os.environ, "DISTMOCAP_UID": "1234", "DISTMOCAP_GID": "1234",
           "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}"}
    for _ in range(2):  # a second `up` keeps the keys it made
        r = subprocess.run(["sh", "-c", script], capture_output=True, text=True, env=env,
                           timeout=120, check=False)
        assert r.returncode == 0, r.stderr
        if _ == 0:
            first = (tmp_path / "coordinator.key_secret").read_bytes()
    assert (tmp_path / "coordinator.key_secret").read_bytes() == first
    coordinator = load_secret(tmp_path / "coordinator.key_secret", "coordinator")
    assert load_authorized(tmp_path / "authorized") == (coordinator.public,)
    for name in names:
        secret = tmp_path / f"{name}.key_secret"
        st = secret.stat()
        assert st.st_mode & 0o777 == 0o600
        assert st.st_uid == (1234 if name == "coordinator" else 1000), name
        assert load_secret(secret, name).public == load_public(tmp_path / f"{name}.key", name)
    assert (tmp_path.stat().st_mode & 0o755) == 0o755


# --------------------------------------------------------------------------------------------
# the commands
# --------------------------------------------------------------------------------------------


def all_commands() -> list[tuple[str, list[str]]]:
    doc = yaml.safe_load(COMPOSE_FILE.read_text(encoding="utf-8"))
    return [(name, argv) for name, service in doc["services"].items()
            for argv in distmocap_commands(service)]


@pytest.mark.parametrize("service, argv", all_commands(),
                         ids=lambda v: v if isinstance(v, str) else " ".join(v))
def test_every_compose_command_is_a_valid_distmocap_command_line(service, argv):
    name, args = argv[0], argv[1:]
    assert name in main.commands, (f"{service}: `distmocap {name}` is not a command "
                                   f"(commands: {sorted(main.commands)})")
    command = main.commands[name]
    # parse the arguments as the command would (options, values, required ones), without
    # running it
    ctx = command.make_context(name, list(args))
    assert ctx.params
    result = CliRunner().invoke(main, [name, "--help"], prog_name="distmocap")
    assert result.exit_code == 0, result.output
    assert f"distmocap {name}" in result.output


def test_generate_writes_the_files_compose_expects(tmp_path, job_doc, monkeypatch):
    doc = yaml.safe_load(COMPOSE_FILE.read_text(encoding="utf-8"))
    (argv,) = distmocap_commands(doc["services"]["capture"])
    config = option(argv, "--config")
    out = tmp_path / "demo"
    monkeypatch.chdir(ROOT)     # the image's working folder holds configs/ (Dockerfile)
    result = CliRunner().invoke(main, ["generate", "--config", config, "--out", str(out),
                                       "--frames", "1", "--quiet"])
    assert result.exit_code == 0, result.output
    written = {p.name for p in out.iterdir()}
    expected = {PurePosixPath(job_doc["capture"][what]).name for what in CAPTURE_FILES}
    assert written == expected


def test_workers_local_header_starts_its_workers():
    with open(WORKERS_LOCAL, "rb") as f:
        doc = tomllib.load(f)
    header = [ln.lstrip("# ").strip() for ln in WORKERS_LOCAL.read_text().splitlines()
              if ln.startswith("#")]
    listens = [shlex.split(ln)[3] for ln in header if ln.startswith("distmocap worker")]
    assert listens == [w["address"] for w in workers_in(doc)]
    assert {urlsplit(a).port for a in listens} == {7101, 7102}
    assert all(urlsplit(a).hostname == "127.0.0.1" for a in listens)
    assert f"distmocap run --config configs/{WORKERS_LOCAL.name}" in header
    assert doc["runtime"]["transport"] == "tcp" and doc["runtime"]["host"] == "127.0.0.1"


# --------------------------------------------------------------------------------------------
# Dockerfile and .dockerignore
# --------------------------------------------------------------------------------------------


def test_dockerfile():
    ins = dockerfile_instructions()
    words = [w for w, _ in ins]
    assert ins[0] == ("FROM", "python:3.11-slim")
    (entrypoint,) = [a for w, a in ins if w == "ENTRYPOINT"]
    assert json.loads(entrypoint) == ["distmocap"]
    runs = " ".join(a for w, a in ins if w == "RUN")
    assert re.search(r"pip install \.(\s|$|&)", runs) and "[test]" not in runs
    users = [a for w, a in ins if w == "USER"]
    assert users and users[-1] not in ("root", "0"), users
    assert words.index("USER") > max(i for i, w in enumerate(words) if w == "RUN")
    env = " ".join(a for w, a in ins if w == "ENV")
    assert "PYTHONUNBUFFERED=1" in env
    cache = re.search(r"NUMBA_CACHE_DIR=(\S+)", env).group(1)
    assert cache.startswith("/tmp/")      # writable whatever the user id
    # configs/ lands in the final working folder, where `--config configs/...` is read
    i = [a.split() for _, a in ins].index(["configs/", "configs/"])
    assert ins[i][0] == "COPY"
    workdirs = [a for w, a in ins if w == "WORKDIR"]
    assert [a for w, a in ins[:i] if w == "WORKDIR"][-1] == workdirs[-1]


def test_dockerignore_keeps_what_the_dockerfile_copies():
    patterns = dockerignore_patterns()
    sources = [src for w, a in dockerfile_instructions() if w == "COPY"
               for src in a.split()[:-1] if not src.startswith("--")]
    assert sources
    for src in sources:
        path = ROOT / src
        assert path.exists(), src
        files = [path] if path.is_file() else [p for p in path.rglob("*") if p.is_file()
                                               and "__pycache__" not in p.parts]
        for f in files:
            rel = f.relative_to(ROOT).as_posix()
            assert not dockerignored(rel, patterns), rel
    for rel in ("configs/compose.toml", "configs/demo.toml", "distmocap/cli.py",
                "distmocap/runtime/wire.py", "pyproject.toml", "README.md"):
        assert not dockerignored(rel, patterns), rel


@pytest.mark.parametrize("rel", [".git/HEAD", ".venv/bin/python", "venv/lib/site.py",
                                 "distmocap-out/demo/recon.csv", "results/demo/summary.json",
                                 "out/small/truth.csv", "distmocap/__pycache__/cli.pyc",
                                 "__pycache__/x.pyc", "distmocap.egg-info/PKG-INFO",
                                 ".pytest_cache/v/cache", ".hypothesis/examples/x",
                                 "tests/test_cli.py", "build/lib/distmocap/cli.py"])
def test_dockerignore_keeps_out(rel):
    assert dockerignored(rel, dockerignore_patterns()), rel


# --------------------------------------------------------------------------------------------
# the run configs
# --------------------------------------------------------------------------------------------


def test_compose_toml_loads_as_a_job_config():
    from distmocap.jobs import JobConfig, load_job
    scene, job = load_job(COMPOSE_TOML)
    assert scene is None and isinstance(job, JobConfig)
    assert job.capture.calibration == "/data/demo/calibration.toml"
    assert job.run.mode == "distributed" and job.run.out_dir == "/results/demo"
    rt = job.runtime
    assert rt.transport == "tcp" and rt.host == "0.0.0.0" and rt.advertise == "coordinator"
    assert rt.batch_frames == 8
    assert [w.address for w in rt.workers] == [f"tcp://worker{i}:7100" for i in (1, 2, 3)]
    assert [w.name for w in rt.workers] == ["worker1", "worker2", "worker3"]
    assert rt.secret_key == "/keys/coordinator.key_secret"
    assert [w.public_key for w in rt.workers] == [f"/keys/worker{i}.key" for i in (1, 2, 3)]


def test_workers_local_is_the_demo_over_two_local_workers():
    from distmocap.jobs import load_job
    scene, job = load_job(WORKERS_LOCAL)
    demo_scene, demo_job = load_job(ROOT / "configs" / "demo.toml")
    assert scene == demo_scene
    assert job.run.mode == "distributed" == demo_job.run.mode
    assert job.reconstruction == demo_job.reconstruction
    rt = job.runtime
    assert rt.transport == "tcp" and rt.host == "127.0.0.1"
    assert rt.batch_frames == demo_job.runtime.batch_frames
    assert [w.address for w in rt.workers] == ["tcp://127.0.0.1:7101", "tcp://127.0.0.1:7102"]


# --------------------------------------------------------------------------------------------
# README
# --------------------------------------------------------------------------------------------


def readme_section(heading: str) -> str:
    text = README.read_text(encoding="utf-8")
    m = re.search(rf"^## {re.escape(heading)}\n(.*?)(?=^## |\Z)", text,
                  flags=re.MULTILINE | re.DOTALL)
    assert m, f"README.md has no section {heading!r}"
    return m.group(1)


def test_readme_section_shows_compose_and_the_native_topology():
    body = readme_section("Several machines: docker-compose")
    for needle in ("docker compose up --build", "docker-compose up --build",
                   "configs/compose.toml", "configs/workers-local.toml", "results/demo",
                   "distmocap worker --listen tcp://127.0.0.1:7101",
                   "distmocap worker --listen tcp://127.0.0.1:7102",
                   "distmocap run --config configs/workers-local.toml"):
        assert needle in body, needle
    for service in SERVICES:
        assert f"`{service}" in body, service


def test_readme_quick_start_is_two_commands():
    body = readme_section("Quick start")
    (block,) = re.findall(r"```bash\n(.*?)```", body, flags=re.DOTALL)
    assert len(block.strip().splitlines()) == 2
