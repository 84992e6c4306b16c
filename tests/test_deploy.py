"""The deploy/ files agree with the code: commands parse with the real CLI parsers, ports and names
match the router configs, and each deployment has the parts it needs.

JSON5 is read with zenoh.Config (which also validates every key); YAML with PyYAML.
"""

from __future__ import annotations

import argparse
import re
import shlex
import subprocess
import tomllib
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import pytest
import zenoh

from demewalk.common.zconf import DEFAULT_PORT
from demewalk.master.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
ZENOH_DIR = DEPLOY / "zenoh"
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
DEMEWALK_IMAGE = "demewalk:"
ZENOH_IMAGE = "eclipse/zenoh:"


def _yaml_docs(path: Path) -> list[Any]:
    yaml = pytest.importorskip("yaml")
    return [d for d in yaml.safe_load_all(path.read_text()) if d is not None]


def _json(conf: zenoh.Config, key: str) -> Any:
    import json

    return json.loads(conf.get_json(key))


def _port(endpoint: str) -> int:
    """The port of a zenoh endpoint such as tcp/router:7447 or tls/[::1]:7447."""
    m = re.fullmatch(r"(tcp|tls|udp|quic)/(.+):(\d+)", endpoint)
    assert m, f"not a zenoh endpoint with a port: {endpoint!r}"
    return int(m.group(3))


def _parse(argv: Sequence[str], where: str) -> argparse.Namespace:
    """argv parsed by the real `demewalk` parser; a test failure naming where it came from if not."""
    try:
        return build_parser().parse_args(list(argv))
    except SystemExit as exc:
        pytest.fail(f"{where}: `demewalk {shlex.join(argv)}` does not parse (argparse exit {exc.code})")


def _endpoints(args: argparse.Namespace) -> list[str]:
    return [*getattr(args, "connect", []), *getattr(args, "listen", [])]


# -- the zenoh configs ----------------------------------------------------------------------------
def _router_port(name: str) -> int:
    conf = zenoh.Config.from_file(str(ZENOH_DIR / name))
    assert _json(conf, "mode") == "router"
    assert _json(conf, "scouting/multicast/enabled") is False
    (endpoint,) = _json(conf, "listen/endpoints")
    return _port(endpoint)


def test_router_configs_listen_on_the_default_port() -> None:
    assert _router_port("router.json5") == DEFAULT_PORT == 7447
    assert _router_port("router-tls.json5") == DEFAULT_PORT
    tls = zenoh.Config.from_file(str(ZENOH_DIR / "router-tls.json5"))
    assert _json(tls, "listen/endpoints")[0].startswith("tls/")
    assert _json(tls, "access_control/enabled") is True
    assert _json(tls, "access_control/default_permission") == "deny"


def test_client_tls_config_matches_the_router_certificates_and_users(tmp_path: Path) -> None:
    client = zenoh.Config.from_file(str(ZENOH_DIR / "client-tls.json5"))
    router = zenoh.Config.from_file(str(ZENOH_DIR / "router-tls.json5"))
    assert _json(client, "mode") == "client"
    assert _json(client, "scouting/multicast/enabled") is False
    assert [_port(e) for e in _json(client, "connect/endpoints")] == [DEFAULT_PORT]
    assert all(e.startswith("tls/") for e in _json(client, "connect/endpoints"))
    assert _json(client, "transport/link/tls/enable_mtls") is _json(router, "transport/link/tls/enable_mtls") is True

    # make-certs.sh writes every file the two configs name, and the certificates verify.
    subprocess.run(["sh", str(ZENOH_DIR / "make-certs.sh"), str(tmp_path)], check=True, timeout=60,
                   capture_output=True)
    named = [_json(router, f"transport/link/tls/{k}") for k in
             ("listen_private_key", "listen_certificate", "root_ca_certificate")]
    named += [_json(client, f"transport/link/tls/{k}") for k in
              ("connect_private_key", "connect_certificate", "root_ca_certificate")]
    for path in named:
        assert (tmp_path / Path(path).name).is_file(), f"make-certs.sh does not make {Path(path).name}"
    for pem in ("router.pem", "master.pem", "worker.pem", "status.pem"):
        out = subprocess.run(["openssl", "verify", "-CAfile", str(tmp_path / "ca.pem"), str(tmp_path / pem)],
                             capture_output=True, text=True, timeout=30)
        assert out.returncode == 0, out.stdout + out.stderr
    sans = subprocess.run(["openssl", "x509", "-in", str(tmp_path / "router.pem"), "-noout", "-ext", "subjectAltName"],
                          capture_output=True, text=True, check=True, timeout=30).stdout
    assert "DNS:localhost" in sans and "IP Address:127.0.0.1" in sans, sans

    # users.txt.example: the router's dictionary (named users.txt), the client's user, every ACL user.
    assert Path(_json(router, "transport/auth/usrpwd/dictionary_file")).name + ".example" == "users.txt.example"
    lines = (ZENOH_DIR / "users.txt.example").read_text().splitlines()
    users = dict(line.split(":", 1) for line in lines if line)
    assert all(":" in line for line in lines if line), "zenoh refuses any other line (comments too)"
    assert users.get(_json(client, "transport/auth/usrpwd/user")) == _json(client, "transport/auth/usrpwd/password")
    acl_users = {u for s in _json(router, "access_control/subjects") for u in s.get("usernames") or []}
    assert acl_users == set(users), (acl_users, set(users))
    rule_ids = {r["id"] for r in _json(router, "access_control/rules")}
    subject_ids = {s["id"] for s in _json(router, "access_control/subjects")}
    for pol in _json(router, "access_control/policies"):
        assert set(pol["rules"]) <= rule_ids and set(pol["subjects"]) <= subject_ids, pol


def test_shell_scripts_are_valid() -> None:
    for script, shell in ((ZENOH_DIR / "make-certs.sh", "sh"), (DEPLOY / "slurm" / "demewalk.sbatch", "bash")):
        out = subprocess.run([shell, "-n", str(script)], capture_output=True, text=True, timeout=30)
        assert out.returncode == 0, f"{script.name}: {out.stderr}"


# -- compose and Kubernetes: one image, one set of commands --------------------------------------
def _host_port(mapping: str) -> int:
    """The host side of a compose port mapping such as "${DEMEWALK_PORT:-7447}:7447", at its default."""
    host = mapping.rsplit(":", 1)[0]
    m = re.fullmatch(r"\$\{\w+:-(\d+)\}|(\d+)", host)
    assert m, mapping
    return int(m.group(1) or m.group(2))


def _compose() -> dict[str, Any]:
    (doc,) = _yaml_docs(DEPLOY / "compose" / "compose.yaml")
    return doc


def test_compose() -> None:
    path = DEPLOY / "compose" / "compose.yaml"
    doc = _compose()
    services: dict[str, Any] = doc["services"]
    assert all(svc["image"].startswith(DEMEWALK_IMAGE) for svc in services.values()), "one image, no pulls"

    router = services["router"]
    args = _parse(router["command"], "compose router")
    assert args.command == "router" and [_port(ep) for ep in args.listen] == [DEFAULT_PORT]
    (mapping,) = router["ports"]
    assert _host_port(mapping) == DEFAULT_PORT and mapping.endswith(f":{DEFAULT_PORT}"), "outside: <host>:7447"

    build = services["master"]["build"]
    assert (path.parent / build["context"] / build["dockerfile"]).resolve() == DEPLOY / "Dockerfile"
    for name, svc in services.items():
        args = _parse(svc["command"], f"compose service {name}")
        for ep in getattr(args, "connect", []):
            assert _port(ep) == DEFAULT_PORT and ep.split("/")[1].split(":")[0] == "router", ep

    master = services["master"]
    args = _parse(master["command"], "compose master")
    assert args.command == "master"
    volume, target = master["volumes"][0].split(":")[:2]
    assert volume in doc["volumes"], "the master's database needs a named volume"
    assert Path(args.db).parent == Path(target)
    assert master["restart"] == "on-failure", "a finished run (exit 0) stays down; a crash resumes"

    worker = services["worker"]
    assert _parse(worker["command"], "compose worker").command == "worker"
    assert "container_name" not in worker and "ports" not in worker, "--scale worker=N needs neither"


def _kube() -> dict[str, dict[str, dict[str, Any]]]:
    by_kind: dict[str, dict[str, dict[str, Any]]] = {}
    for d in _yaml_docs(DEPLOY / "kubernetes" / "demewalk.yaml"):
        by_kind.setdefault(d["kind"], {})[d["metadata"]["name"]] = d
    return by_kind


def _containers(obj: dict[str, Any]) -> list[dict[str, Any]]:
    return list(obj["spec"]["template"]["spec"]["containers"])


def test_kubernetes() -> None:
    by_kind = _kube()
    deployments = by_kind["Deployment"]

    router = deployments["demewalk-router"]
    (rc,) = _containers(router)
    assert [p["containerPort"] for p in rc["ports"]] == [DEFAULT_PORT]
    (svc_name, service), = by_kind["Service"].items()
    assert service["spec"]["selector"].items() <= router["spec"]["template"]["metadata"]["labels"].items()
    assert [(p["port"], p["targetPort"]) for p in service["spec"]["ports"]] == [(DEFAULT_PORT, DEFAULT_PORT)]

    for name, dep in deployments.items():
        assert dep["spec"]["selector"]["matchLabels"].items() <= dep["spec"]["template"]["metadata"]["labels"].items()
        for c in _containers(dep):
            assert c["image"].startswith(DEMEWALK_IMAGE)
            assert "command" not in c, "the image's ENTRYPOINT runs demewalk"
            args = _parse(c["args"], f"kubernetes {name}")
            for ep in getattr(args, "connect", []):
                assert ep.split("/")[1] == f"{svc_name}:{DEFAULT_PORT}", ep

    master = deployments["demewalk-master"]
    assert master["spec"]["replicas"] == 1 and master["spec"]["strategy"]["type"] == "Recreate"
    (mc,) = _containers(master)
    args = _parse(mc["args"], "kubernetes master")
    assert args.command == "master"
    (db_volume,) = master["spec"]["template"]["spec"]["volumes"]
    assert db_volume["persistentVolumeClaim"]["claimName"] in by_kind["PersistentVolumeClaim"]
    (db_mount,) = mc["volumeMounts"]
    assert db_mount["name"] == db_volume["name"] and Path(args.db).parent == Path(db_mount["mountPath"])

    (wc,) = _containers(deployments["demewalk-worker"])
    assert _parse(wc["args"], "kubernetes worker").command == "worker"


def test_kubernetes_and_compose_agree() -> None:
    """The same image, commands, router port and name, and database volume and path in both."""
    services = _compose()["services"]
    kube = _kube()
    containers = {
        role: _containers(kube["Deployment"][f"demewalk-{role}"])[0] for role in ("router", "master", "worker")
    }
    for role, c in containers.items():
        assert c["image"] == services[role]["image"], role
        assert c["args"] == services[role]["command"], f"{role}: {c['args']} vs {services[role]['command']}"
    (svc_name,) = kube["Service"]
    assert svc_name == "router", "compose's service name is the router's host name in both"
    (port,) = kube["Service"][svc_name]["spec"]["ports"]
    assert port["port"] == _host_port(services["router"]["ports"][0])
    volume, target = services["master"]["volumes"][0].split(":")[:2]
    (mount,) = containers["master"]["volumeMounts"]
    (claim,) = kube["PersistentVolumeClaim"]
    assert (mount["mountPath"], claim) == (target, volume)


# -- Slurm ----------------------------------------------------------------------------------------
def _shell_lines(text: str) -> Iterator[str]:
    """The script's logical lines: continuations joined, comments and blank lines dropped."""
    for line in text.replace("\\\n", " ").splitlines():
        line = line.split(" #", 1)[0].strip()
        if line and not line.startswith("#"):
            yield line


def test_slurm_starts_router_and_master_on_the_first_node_and_workers_on_all() -> None:
    text = (DEPLOY / "slurm" / "demewalk.sbatch").read_text()
    lines = list(_shell_lines(text))
    assert 'HEAD=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1)' in lines
    port_line = next(line for line in lines if line.startswith("PORT="))
    assert port_line == f'PORT="${{DEMEWALK_PORT:-{DEFAULT_PORT}}}"', port_line
    port = DEFAULT_PORT

    steps: dict[str, tuple[list[str], argparse.Namespace]] = {}
    for i, line in enumerate(lines):
        if not line.startswith("srun "):
            continue
        words = shlex.split(line.removesuffix("&"))
        at = words.index("$DEMEWALK")
        argv = [w.replace("$PORT", str(port)).replace("$HEAD", "node1").replace("$DB", "runs/demewalk.db")
                .replace("$GENERATIONS", "5000") for w in words[at + 1:] if w != "${DEMEWALK_MASTER_ARGS:-}"]
        args = _parse(argv, "slurm")
        steps[args.command] = (words[1:at], args)
        if args.command == "master":
            assert lines[i + 1] == "MASTER=$!" and 'wait "$MASTER"' in lines[i + 2:]
    assert set(steps) == {"router", "master", "worker"}

    for role in ("router", "master"):
        opts, args = steps[role]
        assert {"--nodes=1", "--ntasks=1", "--overlap"} <= set(opts), (role, opts)
        assert opts[opts.index("-w") + 1] == "$HEAD", (role, opts)
    assert [_port(ep) for ep in steps["router"][1].listen] == [port]
    opts, args = steps["worker"]
    assert {'--nodes=$SLURM_JOB_NUM_NODES', "--ntasks-per-node=1"} <= set(opts), opts
    assert "-w" not in opts and "--exact" not in opts, "workers need every node and all of its CPUs"
    assert args.processes == 0, "one evaluating process per core"
    for role in ("master", "worker"):
        assert steps[role][1].connect == [f"tcp/node1:{port}"], role


# -- systemd --------------------------------------------------------------------------------------
def _unit(path: Path) -> dict[str, dict[str, str]]:
    sections: dict[str, dict[str, str]] = {}
    current: dict[str, str] = {}
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            current = sections.setdefault(line.strip("[]"), {})
        else:
            key, value = line.split("=", 1)
            current[key.strip()] = value.strip()
    return sections


def test_systemd_units() -> None:
    units = {p.name: _unit(p) for p in sorted((DEPLOY / "systemd").glob("*.service"))}
    assert {"demewalk-router.service", "demewalk-master.service", "demewalk-worker@.service"} <= set(units)
    parsed: dict[str, argparse.Namespace] = {}
    for name, unit in units.items():
        exe, *argv = shlex.split(unit["Service"]["ExecStart"].replace("%i", "router.example.org"))
        assert exe.endswith("/.venv/bin/demewalk") and exe.startswith("/"), exe
        parsed[name] = args = _parse(argv, f"systemd {name}")
        assert all(_port(ep) == DEFAULT_PORT for ep in _endpoints(args)), name
        for dep in unit["Unit"].get("After", "").split() + unit["Unit"].get("Wants", "").split():
            assert dep.endswith(".target") or dep in units, f"{name} names unknown unit {dep}"
        assert unit["Install"]["WantedBy"] == "multi-user.target"
    assert parsed["demewalk-router.service"].command == "router"
    master = units["demewalk-master.service"]
    assert parsed["demewalk-master.service"].command == "master"
    assert Path(parsed["demewalk-master.service"].db).parent == Path("/var/lib") / master["Service"]["StateDirectory"]
    assert "demewalk-router.service" in master["Unit"]["After"]
    assert "143" in master["Service"]["SuccessExitStatus"].split(), "a stop (SIGTERM, exit 143) is no failure"
    assert parsed["demewalk-worker@.service"].connect == [f"tcp/router.example.org:{DEFAULT_PORT}"]
    # A system user has no home: numba's cache must be a directory the unit brings (else every import
    # of a compiled kernel fails), and the user that deploy/checks/test_systemd.py runs them as has none.
    for name, unit in units.items():
        service = unit["Service"]
        assert service["Environment"] == f"NUMBA_CACHE_DIR=%C/{service['CacheDirectory']}/numba", name


# -- Dockerfile -----------------------------------------------------------------------------------
def _dockerfile_stages() -> list[dict[str, list[str]]]:
    """deploy/Dockerfile's build stages in order, each its instructions' arguments by instruction
    (continued lines joined; the ARGs before the first FROM belong to no stage)."""
    stages: list[dict[str, list[str]]] = []
    text = (DEPLOY / "Dockerfile").read_text()
    lines = [ln for ln in text.splitlines() if not ln.lstrip().startswith("#")]
    for line in "\n".join(lines).replace("\\\n", " ").splitlines():
        if not line.strip():
            continue
        op, arg = line.split(None, 1)
        if op.upper() == "FROM":
            stages.append({})
        if stages:
            stages[-1].setdefault(op.upper(), []).append(" ".join(arg.split()))
    return stages


def test_dockerfile_installs_from_the_wheelhouse_alone() -> None:
    """The base is a build argument; the build installs demewalk from the wheelhouse with no index
    (no network), and the image keeps the venv alone, not the wheels."""
    text = (DEPLOY / "Dockerfile").read_text()
    m = re.search(r"^ARG BASE=python:3\.(\d+)-slim$", text, flags=re.MULTILINE)
    assert m and text.index("ARG BASE") < text.index("FROM"), "the base is a build argument, python:3.11-slim first"
    low, high = re.findall(r"3\.(\d+)", PYPROJECT["project"]["requires-python"])[:2]
    assert int(low) <= int(m.group(1)) < int(high)
    build, image = _dockerfile_stages()
    assert build["FROM"] == ["${BASE} AS build"] and image["FROM"] == ["${BASE}"]
    wheels, dist = [c.split() for c in build["COPY"]]
    assert [wheels[0], dist[0]] == ["build/wheelhouse", "build/dist"], build["COPY"]
    deps, own, warm_up = build["RUN"]
    assert "NUMBA_CACHE_DIR=/opt/demewalk/numba-cache" in warm_up and "--single-process" in warm_up, warm_up
    assert "--no-index" in deps and f"--find-links {wheels[1]} {wheels[1]}/*.whl" in deps, deps
    assert "--no-index --no-deps" in own and f"{dist[1]}/demewalk-*.whl" in own, own
    assert not any(re.search(r"(-e|--editable)\b", run) for run in build["RUN"])
    assert image["COPY"][0].split() == ["--from=build", "/opt/demewalk/venv", "/opt/demewalk/venv"]
    assert "RUN" not in image, "the image is the venv and the entrypoint, nothing run on top"
    assert image["COPY"][2].split() == ["--from=build", "/opt/demewalk/numba-cache", "/opt/demewalk/numba-cache"]
    assert "NUMBA_CACHE_DIR=/opt/demewalk/numba-cache" in image["ENV"], image["ENV"]
    (entry,) = image["ENTRYPOINT"]
    (_, src, dest) = ["", *image["COPY"][1].split()]
    assert entry == f'["{Path(dest).name}"]' and (ROOT / src).is_file()
    assert "demewalk" in PYPROJECT["project"]["scripts"]
    # Only what the build copies is sent to the daemon (not .venv, not runs/ with its databases).
    ignore = [ln for ln in (ROOT / ".dockerignore").read_text().splitlines() if ln and not ln.startswith("#")]
    assert ignore == ["*", f"!{wheels[0]}", f"!{dist[0]}", f"!{src}"], ignore


def test_build_script_and_entrypoint_are_valid_shell() -> None:
    for script, shell in ((DEPLOY / "build-image.sh", "bash"), (DEPLOY / "start-dockerd.sh", "bash"),
                          (DEPLOY / "ci.sh", "bash"), (DEPLOY / "entrypoint.sh", "sh"),
                          (DEPLOY / "get-compose-v2.sh", "bash"), (DEPLOY / "checks" / "systemd-image.sh", "bash")):
        out = subprocess.run([shell, "-n", str(script)], capture_output=True, text=True, timeout=30)
        assert out.returncode == 0, f"{script.name}: {out.stderr}"


# -- the README of deploy/zenoh ------------------------------------------------------------------
def test_readme_commands_parse(monkeypatch: pytest.MonkeyPatch) -> None:
    from demewalk.master import router
    from demewalk.worker import service

    calls: list[tuple[Any, ...]] = []
    monkeypatch.setattr(router, "run_router", lambda *a, **k: calls.append((a, k)) or 0)
    monkeypatch.setattr(router.logging, "basicConfig", lambda **k: None)
    seen: set[str] = set()
    for line in (ZENOH_DIR / "README.md").read_text().splitlines():
        if not line.startswith("    ") or not line.strip():
            continue
        words = shlex.split(line.strip())
        while words and "=" in words[0] and not words[0].startswith("-"):
            words = words[1:]  # VAR=value prefixes
        if not words:
            continue
        where = f"README: {line.strip()}"
        if words[0] == "demewalk":
            _parse(words[1:], where)
        elif words[:3] == ["python", "-m", "demewalk.worker.service"]:
            try:
                service.build_parser().parse_args(words[3:])
            except SystemExit as exc:
                pytest.fail(f"{where}: does not parse ({exc.code})")
        elif words[:3] == ["python", "-m", "demewalk.master.router"]:
            try:
                assert router.main(words[3:]) == 0, where
            except SystemExit as exc:
                pytest.fail(f"{where}: does not parse ({exc.code})")
        elif words[0] in ("zenohd", "sh"):
            files = [w for w in words if w.startswith("deploy/")]
            assert files and all((ROOT / f).is_file() for f in files), where
        else:
            continue
        seen.add(words[0] if words[0] != "python" else words[2])
    assert seen >= {"demewalk", "demewalk.worker.service", "demewalk.master.router", "zenohd", "sh"}, seen
    (args, kwargs), = calls
    assert kwargs["config_file"] == "deploy/zenoh/router-tls.json5" and list(args[0]) == ["tls/0.0.0.0:7447"]
