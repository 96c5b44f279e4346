"""three.js is fetched without Node.js, checked, and a run never fails for want of it.

Every test is offline: a registry (and a proxy) is a ``http.server`` on 127.0.0.1 serving a
small npm-style tarball made here, with its version document; "no network" is a registry
on a closed localhost port. npm, where a test needs it, is a stand-in script.
"""

from __future__ import annotations

import base64
import hashlib
import http.server
import io
import json
import socket
import sys
import tarfile
import threading
import urllib.parse
from pathlib import Path

import numpy as np
import pytest

from rcmsnake.viz import jsassets
from rcmsnake.viz.jsassets import AssetError, fetch_tarball, npm_settings

VERSION = "0.0.1-test"
FILES = {  # the members the viewer reads, with the import specifiers it links
    "package/build/three.core.js": "export const REVISION = 'test';\n",
    "package/build/three.module.js": "export * from './three.core.js';\n",
    "package/examples/jsm/controls/OrbitControls.js": "import { REVISION } from 'three';\n",
    "package/LICENSE": "The MIT License (test tarball)\n",
}


def make_tarball() -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        for name, text in FILES.items():
            data = text.encode()
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    return buf.getvalue()


def integrity(data: bytes) -> str:
    return "sha512-" + base64.b64encode(hashlib.sha512(data).digest()).decode()


class Registry:
    """A local npm registry: ``routes`` maps a URL path to (status, body); ``seen`` logs requests."""

    def __init__(self) -> None:
        self.routes: dict[str, tuple[int, bytes]] = {}
        self.seen: list[str] = []
        registry = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_GET(self) -> None:  # noqa: N802 (http.server's name)
                registry.seen.append(self.path)
                path = urllib.parse.urlsplit(self.path).path  # a proxy request has a full URL
                status, body = registry.routes.get(path, (404, b'{"error":"not found"}'))
                self.send_response(status)
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, *args: object) -> None:
                pass

        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def publish(self, data: bytes, *, listed: str | None = None, host: str | None = None) -> None:
        """Serve ``data`` as three@VERSION; its document lists ``listed`` (default: its hash)."""
        base = host or self.url
        tar_path = f"/three/-/three-{VERSION}.tgz"
        doc = {"name": "three", "version": VERSION,
               "dist": {"tarball": base.rstrip("/") + tar_path, "integrity": listed or integrity(data)}}
        self.routes[f"/three/{VERSION}"] = (200, json.dumps(doc).encode())
        self.routes[tar_path] = (200, data)

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture
def registry():
    r = Registry()
    yield r
    r.close()


@pytest.fixture
def clean_env(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """No proxy, no npm configuration but an empty ``.npmrc``, no npm on PATH, empty cache."""
    import os

    for name in list(os.environ):
        if name.lower() in ("http_proxy", "https_proxy", "all_proxy", "no_proxy") or \
                name.lower().startswith("npm_config_"):
            monkeypatch.delenv(name)
    rc = tmp_path / "npmrc"
    rc.write_text("")
    monkeypatch.setenv("NPM_CONFIG_USERCONFIG", str(rc))
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    monkeypatch.setenv("PATH", str(bin_dir))
    monkeypatch.setenv("RCMSNAKE_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("RCMSNAKE_NO_FETCH", raising=False)
    return tmp_path


def closed_port() -> int:
    """A localhost port nobody listens on (bound, then released)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ----------------------------------------------------------------------------- configuration
def test_the_registry_comes_from_npm_config_registry_then_npmrc(clean_env, monkeypatch):
    assert npm_settings().registry == jsassets.DEFAULT_REGISTRY
    rc = clean_env / "npmrc"
    rc.write_text("; a comment\n# another\nregistry = \"https://mirror.example/npm\"\n"
                  "https-proxy=http://proxy.example:3128\n")
    s = npm_settings()
    assert (s.registry, s.https_proxy, s.source) == ("https://mirror.example/npm/", "http://proxy.example:3128",
                                                      str(rc))
    monkeypatch.setenv("npm_config_registry", "https://env.example/")
    monkeypatch.setenv("https_proxy", "http://envproxy.example:8080")
    s = npm_settings()
    assert (s.registry, s.https_proxy, s.source) == ("https://env.example/", "http://envproxy.example:8080",
                                                      "npm_config_registry")


# ----------------------------------------------------------------------------- the HTTPS route
def test_the_https_route_fetches_and_checks_the_tarball(registry, clean_env, monkeypatch):
    data = make_tarball()
    registry.publish(data)
    monkeypatch.setenv("npm_config_registry", registry.url)
    target = clean_env / "cache" / f"three-{VERSION}.tgz"
    assert fetch_tarball(target, version=VERSION, integrity=integrity(data)) == "https"
    assert target.read_bytes() == data
    assert registry.seen == [f"/three/{VERSION}", f"/three/-/three-{VERSION}.tgz"]
    assert [p.name for p in target.parent.iterdir()] == [target.name]  # no partial file left


def test_a_listed_integrity_other_than_the_pinned_one_is_refused(registry, clean_env, monkeypatch):
    data = make_tarball()
    registry.publish(data, listed=integrity(b"another package"))
    monkeypatch.setenv("npm_config_registry", registry.url)
    target = clean_env / "cache" / "three.tgz"
    with pytest.raises(AssetError, match="lists integrity .* not the pinned one") as err:
        fetch_tarball(target, version=VERSION, integrity=integrity(data))
    assert "npm: npm is not installed" in str(err.value)
    assert not target.exists()
    assert registry.seen == [f"/three/{VERSION}"]  # the tarball itself was never downloaded


def test_a_tarball_whose_hash_differs_is_refused_and_not_cached(registry, clean_env, monkeypatch):
    data = make_tarball()
    registry.publish(data)
    tampered = data[:-1] + bytes([data[-1] ^ 1])
    registry.routes[f"/three/-/three-{VERSION}.tgz"] = (200, tampered)
    monkeypatch.setenv("npm_config_registry", registry.url)
    target = clean_env / "cache" / "three.tgz"
    with pytest.raises(AssetError, match="SHA-512 differs from the pinned integrity"):
        fetch_tarball(target, version=VERSION, integrity=integrity(data))
    assert not target.exists() and not list(target.parent.glob("*.part"))


def test_the_proxy_of_the_npm_configuration_is_used(registry, clean_env):
    """The registry's host does not resolve; only the proxy (the local server) can answer."""
    data = make_tarball()
    registry.publish(data, host="http://registry.invalid/")
    (clean_env / "npmrc").write_text(f"registry=http://registry.invalid/\nproxy={registry.url}\n")
    target = clean_env / "cache" / "three.tgz"
    assert fetch_tarball(target, version=VERSION, integrity=integrity(data)) == "https"
    assert registry.seen[0] == f"http://registry.invalid/three/{VERSION}"  # a proxy request
    assert target.read_bytes() == data


def test_without_network_or_npm_every_route_is_named_and_the_fix_given(clean_env, monkeypatch):
    monkeypatch.setenv("npm_config_registry", f"http://127.0.0.1:{closed_port()}/")
    target = clean_env / "cache" / "three.tgz"
    with pytest.raises(AssetError) as err:
        fetch_tarball(target, version=VERSION, integrity=integrity(b"x"))
    text = str(err.value)
    assert "https: http://127.0.0.1:" in text and "refused" in text.lower()
    assert "npm: npm is not installed" in text
    assert "python -m rcmsnake.viz.jsassets" in text and "\n" not in text
    assert not target.exists()


# ----------------------------------------------------------------------------- the npm route
def _fake_npm(bin_dir: Path, tarball: Path, log: Path) -> None:
    """An ``npm`` that logs its arguments and 'packs' ``tarball`` into --pack-destination."""
    script = bin_dir / "npm"
    script.write_text(
        f"#!{sys.executable}\n"
        "import shutil, sys\n"
        f"open({str(log)!r}, 'a').write(' '.join(sys.argv[1:]) + '\\n')\n"
        "dest = sys.argv[sys.argv.index('--pack-destination') + 1]\n"
        f"shutil.copy({str(tarball)!r}, dest + '/three-{VERSION}.tgz')\n"
    )
    script.chmod(0o755)


def test_npm_pack_is_the_second_route(clean_env, monkeypatch):
    data = make_tarball()
    source = clean_env / "packed.tgz"
    source.write_bytes(data)
    log = clean_env / "npm.log"
    _fake_npm(clean_env / "bin", source, log)
    monkeypatch.setenv("npm_config_registry", f"http://127.0.0.1:{closed_port()}/")  # HTTPS fails
    target = clean_env / "cache" / "three.tgz"
    assert fetch_tarball(target, version=VERSION, integrity=integrity(data)) == "npm"
    assert target.read_bytes() == data
    assert log.read_text().startswith(f"pack three@{VERSION} --pack-destination ")
    # and its tarball is checked like the HTTPS route's
    target.unlink()
    with pytest.raises(AssetError, match="npm gave a three@.* SHA-512 differs"):
        fetch_tarball(target, version=VERSION, integrity=integrity(b"another"))
    assert not target.exists()


# ----------------------------------------------------------------------------- the viewer's files
def test_three_sources_fetches_once_then_reads_the_cache(registry, clean_env, monkeypatch):
    data = make_tarball()
    registry.publish(data)
    monkeypatch.setenv("npm_config_registry", registry.url)
    monkeypatch.setattr(jsassets, "THREE_VERSION", VERSION)
    monkeypatch.setattr(jsassets, "THREE_INTEGRITY", integrity(data))
    src = jsassets.three_sources()
    assert src.version == VERSION and src.tarball == clean_env / "cache" / f"three-{VERSION}.tgz"
    assert src.module == FILES["package/build/three.module.js"]
    assert src.license.startswith("The MIT License")
    assert jsassets.three_sources().core == FILES["package/build/three.core.js"]
    assert len(registry.seen) == 2  # the second call read the cache


# ----------------------------------------------------------------------------- a run without it
def test_simulate_offline_without_npm_finishes_and_says_how_to_get_the_viewer(
        clean_env, monkeypatch, capsys):
    """The first command, with no Node.js, an empty cache and no network: the run completes."""
    from rcmsnake.cli import main
    from rcmsnake.planning.paths import write_path_csv
    from rcmsnake.scenario import load_scenario

    monkeypatch.setenv("npm_config_registry", f"http://127.0.0.1:{closed_port()}/")
    point = load_scenario().build().path_world[0]
    path = write_path_csv(clean_env / "p.csv", np.array([point, point + [0.002, 0.0, 0.0]]))
    out = clean_env / "res"
    rc = main(["simulate", "--path", str(path), "--path-frame", "world", "--no-plots", "--out", str(out)])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert sorted(p.name for p in out.iterdir()) == ["metrics.json", "trajectory.csv"]
    lines = [line for line in captured.err.splitlines() if line.startswith("rcmsnake: ")]  # not the phases
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("rcmsnake: viewer.html not written: ")
    assert "python -m rcmsnake.viz.jsassets" in lines[0]
    assert lines[0].endswith(f"'rcmsnake view {out.resolve()}'")
    assert "outputs written to" in captured.out


def test_ci_needs_no_node_js():
    ci = (Path(__file__).resolve().parent.parent / ".ci" / "run").read_text(encoding="utf-8")
    commands = [line for line in ci.splitlines() if line.strip() and not line.lstrip().startswith("#")]
    assert not [line for line in commands if "npm" in line]
    assert ".venv/bin/python -m rcmsnake.viz.jsassets" in commands
