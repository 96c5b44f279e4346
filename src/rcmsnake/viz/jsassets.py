"""three.js for the viewer page, taken from the npm registry at build time and cached.

Nothing of three.js is kept in the repository. The first viewer build fetches the npm tarball
of ``three@VERSION`` once, checks it against the pinned SHA-512 integrity and keeps it in the
user cache (``$RCMSNAKE_CACHE``, else ``$XDG_CACHE_HOME/rcmsnake``, else
``~/.cache/rcmsnake``); every later build reads the files it needs straight from that
tarball, checking the integrity again.

Two routes fetch it, tried in this order:

1. **HTTPS** with Python's standard library: the registry's version document
   (``REGISTRY/three/VERSION``) gives the tarball's URL and ``dist.integrity``, which must
   equal the pinned one; the tarball must hash to it. The registry is npm's own setting
   (``npm_config_registry`` in the environment, else a ``registry=`` line of the user's
   ``.npmrc``, ``$NPM_CONFIG_USERCONFIG`` or ``~/.npmrc``; default ``registry.npmjs.org``),
   and so are the proxies (``https_proxy``/``http_proxy`` in the environment, else
   ``https-proxy=``/``proxy=`` in ``.npmrc``). No Node.js needed.
2. **npm** (``npm pack three@VERSION``), when the npm client is installed: it also knows
   registry set-ups the first route does not (authentication, certificates).

With ``RCMSNAKE_NO_FETCH=1`` nothing is fetched (tests and offline machines): a missing
tarball is then an error saying how to get it. A run never fails for want of three.js: it
writes its other outputs and says how to get the viewer (see
:func:`rcmsnake.viz.viewer.write_viewer_or_explain`).

``python -m rcmsnake.viz.jsassets`` fetches the tarball (CI runs it before the tests).
"""

from __future__ import annotations

import base64
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import tarfile
import tempfile
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

from ..errors import RcmSnakeError

__all__ = ["DEFAULT_REGISTRY", "THREE_INTEGRITY", "THREE_VERSION", "AssetError", "NpmSettings",
           "ThreeSources", "cache_dir", "fetch_tarball", "npm_settings", "three_sources"]

THREE_VERSION = "0.187.0"
"""The three.js release the page is built with (npm package ``three``, MIT licence)."""

THREE_INTEGRITY = (
    "sha512-Qiu7R+Cmh8CstZsY1uJOSWnVlfo7ZtNLV7mF8Jltk3LB3AtDu9cRZlcnRKkAk8Y4z6KKw35z7Y7Urd7jWY8etA=="
)
"""The registry's ``dist.integrity`` of ``three@THREE_VERSION`` (``npm view three@0.187.0
dist.integrity``): a tarball with another hash is refused."""

DEFAULT_REGISTRY = "https://registry.npmjs.org/"

_MEMBERS = {
    "core": "package/build/three.core.js",
    "module": "package/build/three.module.js",
    "orbit": "package/examples/jsm/controls/OrbitControls.js",
    "license": "package/LICENSE",
}
# Import specifiers the page rewrites to in-page blob URLs: each must occur in its file.
CORE_IMPORT = "from './three.core.js'"
THREE_IMPORT = "from 'three'"
_NPM_TIMEOUT_S = 300
_HTTP_TIMEOUT_S = 60  # per request (urllib's socket timeout: a stalled transfer fails too)
_MAX_DOCUMENT_BYTES = 64 << 20  # three's tarball is ~7 MB; a larger answer is not it
_HOW_TO_GET = "python -m rcmsnake.viz.jsassets"


class AssetError(RcmSnakeError):
    """three.js could not be found in the cache nor fetched from the npm registry."""


@dataclass(frozen=True)
class ThreeSources:
    """The three.js files the viewer embeds, as text, and where they came from."""

    version: str
    core: str
    module: str
    orbit_controls: str
    license: str
    tarball: Path


@dataclass(frozen=True)
class NpmSettings:
    """The npm configuration the HTTPS route honours."""

    registry: str
    https_proxy: str | None
    http_proxy: str | None
    source: str  # where the registry came from ("default", "npm_config_registry", a .npmrc path)


def cache_dir() -> Path:
    """The rcmsnake cache folder (not created here)."""
    env = os.environ.get("RCMSNAKE_CACHE")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "rcmsnake"


def _tarball_path() -> Path:
    return cache_dir() / f"three-{THREE_VERSION}.tgz"


def _integrity(data: bytes) -> str:
    return "sha512-" + base64.b64encode(hashlib.sha512(data).digest()).decode("ascii")


# --------------------------------------------------------------------------- npm configuration
def _npm_env(env: Mapping[str, str], key: str) -> str | None:
    """An ``npm_config_KEY`` variable (npm reads them case-insensitively, ``-`` as ``_``)."""
    want = "npm_config_" + key.replace("-", "_")
    for name, value in env.items():
        if name.lower() == want and value.strip():
            return value.strip()
    return None


def _read_npmrc(path: Path, env: Mapping[str, str]) -> dict[str, str]:
    """``key=value`` lines of an ``.npmrc`` (``;``/``#`` comments, ``${VAR}`` expanded);
    an unreadable file is no configuration."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError):
        return {}
    out: dict[str, str] = {}
    for line in text.splitlines():
        line = line.strip()
        if not line or line[0] in ";#" or "=" not in line:
            continue
        key, value = (part.strip() for part in line.split("=", 1))
        if len(value) >= 2 and value[0] == value[-1] and value[0] in "\"'":
            value = value[1:-1]
        out[key.lower()] = re.sub(r"\$\{([^}]+)\}", lambda m: env.get(m.group(1), ""), value)
    return out


def npm_settings(env: Mapping[str, str] | None = None) -> NpmSettings:
    """The registry and proxies npm would use: ``npm_config_*`` environment variables, else
    the user's ``.npmrc`` (``$NPM_CONFIG_USERCONFIG``, else ``~/.npmrc``); proxies also from
    ``https_proxy``/``http_proxy``."""
    env = os.environ if env is None else env
    userconfig = _npm_env(env, "userconfig")
    rc_path = Path(userconfig).expanduser() if userconfig else Path.home() / ".npmrc"
    rc = _read_npmrc(rc_path, env)
    registry, source = DEFAULT_REGISTRY, "default"
    if _npm_env(env, "registry"):
        registry, source = _npm_env(env, "registry") or registry, "npm_config_registry"
    elif rc.get("registry"):
        registry, source = rc["registry"], str(rc_path)

    def proxy(npm_key: str, env_key: str) -> str | None:
        found = _npm_env(env, npm_key) or env.get(env_key) or env.get(env_key.upper()) or rc.get(npm_key)
        return found or None

    https = proxy("https-proxy", "https_proxy") or proxy("proxy", "http_proxy")
    return NpmSettings(registry if registry.endswith("/") else registry + "/", https,
                       proxy("proxy", "http_proxy"), source)


# --------------------------------------------------------------------------- route 1: HTTPS
def _opener(settings: NpmSettings) -> urllib.request.OpenerDirector:
    proxies = {k: v for k, v in (("https", settings.https_proxy), ("http", settings.http_proxy)) if v}
    # ProxyHandler({}) would switch proxies off; without explicit ones urllib reads the
    # environment (and no_proxy) itself.
    handler = urllib.request.ProxyHandler(proxies) if proxies else urllib.request.ProxyHandler()
    return urllib.request.build_opener(handler)


def _get(opener: urllib.request.OpenerDirector, url: str, accept: str) -> bytes:
    request = urllib.request.Request(url, headers={"Accept": accept, "User-Agent": "rcmsnake"})
    with opener.open(request, timeout=_HTTP_TIMEOUT_S) as response:
        data = response.read(_MAX_DOCUMENT_BYTES + 1)
    if len(data) > _MAX_DOCUMENT_BYTES:
        raise AssetError(f"{url}: answer larger than {_MAX_DOCUMENT_BYTES >> 20} MB")
    return data


def _describe(err: BaseException) -> str:
    if isinstance(err, urllib.error.HTTPError):
        return f"HTTP {err.code} {err.reason}"
    if isinstance(err, urllib.error.URLError):
        return str(err.reason)
    return str(err) or type(err).__name__


def _fetch_https(target: Path, package: str, version: str, integrity: str) -> None:
    """The registry's version document, then its tarball, checked against ``integrity``."""
    settings = npm_settings()
    opener = _opener(settings)
    doc_url = urllib.parse.urljoin(settings.registry, f"{urllib.parse.quote(package)}/{version}")
    try:
        document = json.loads(_get(opener, doc_url, "application/json"))
        dist = document["dist"]
        tarball_url, listed = str(dist["tarball"]), str(dist["integrity"])
    except (urllib.error.URLError, OSError, ValueError) as err:
        raise AssetError(f"{doc_url}: {_describe(err)}") from None
    except (KeyError, TypeError):
        raise AssetError(f"{doc_url}: not an npm version document (no dist.tarball, "
                         "dist.integrity)") from None
    if listed != integrity:
        raise AssetError(f"{doc_url}: the registry lists integrity {listed[:20]}... for {package}@{version}, "
                         "not the pinned one; refusing it")
    try:
        data = _get(opener, tarball_url, "application/octet-stream")
    except (urllib.error.URLError, OSError) as err:
        raise AssetError(f"{tarball_url}: {_describe(err)}") from None
    if _integrity(data) != integrity:
        raise AssetError(f"{tarball_url}: SHA-512 differs from the pinned integrity of {package}@{version}; "
                         "refusing it")
    _store(target, data)


def _store(target: Path, data: bytes) -> None:
    """Write ``data`` to ``target`` atomically (a half-written tarball is never cached)."""
    _make_cache(target.parent)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".part")
    try:
        with os.fdopen(fd, "wb") as fh:
            os.fchmod(fh.fileno(), 0o644)  # mkstemp's 0600 would hide the cache from other users
            fh.write(data)
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _make_cache(folder: Path) -> None:
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise AssetError(f"cannot create the cache folder {folder}: {err.strerror or err}") from None


# --------------------------------------------------------------------------- route 2: npm pack
def _fetch_npm(target: Path, package: str, version: str, integrity: str) -> None:
    """Run ``npm pack PACKAGE@VERSION`` into a temporary folder; move the checked tarball to ``target``."""
    npm = shutil.which("npm")
    if npm is None:
        raise AssetError("npm is not installed")
    _make_cache(target.parent)
    spec = f"{package}@{version}"
    with tempfile.TemporaryDirectory(dir=target.parent, prefix=".npm-pack-") as tmp:
        try:
            proc = subprocess.run(
                [npm, "pack", spec, "--pack-destination", tmp, "--silent"],
                cwd=tmp, capture_output=True, text=True, timeout=_NPM_TIMEOUT_S, check=False,
            )
        except (OSError, subprocess.TimeoutExpired) as err:
            raise AssetError(f"npm pack {spec} failed: {err}") from None
        got = Path(tmp) / f"{package}-{version}.tgz"
        if proc.returncode != 0 or not got.is_file():
            last = (proc.stderr.strip().splitlines() or ["no message"])[-1]
            raise AssetError(f"npm pack {spec} failed (exit {proc.returncode}: {last})")
        if _integrity(got.read_bytes()) != integrity:
            raise AssetError(f"npm gave a {spec} tarball whose SHA-512 differs from the pinned integrity; "
                             "refusing it")
        os.replace(got, target)


_ROUTES: tuple[tuple[str, Callable[[Path, str, str, str], None]], ...] = (
    ("https", _fetch_https), ("npm", _fetch_npm))


def fetch_tarball(target: Path, *, package: str = "three", version: str = THREE_VERSION,
                  integrity: str = THREE_INTEGRITY) -> str:
    """Fetch ``package@version``'s npm tarball to ``target``, checked against ``integrity``.

    Tries the HTTPS route, then ``npm pack``; returns the name of the route that worked.

    Raises:
        AssetError: every route failed (the message names each one's reason).
    """
    reasons = []
    for name, route in _ROUTES:
        try:
            route(Path(target), package, version, integrity)
        except AssetError as err:
            reasons.append(f"{name}: {err}")
            continue
        return name
    raise AssetError(
        f"cannot fetch {package}@{version} from the npm registry ({'; '.join(reasons)}); run "
        f"'{_HOW_TO_GET}' once with network access, or put {target.name} (npm pack "
        f"{package}@{version}) in {Path(target).parent}"
    )


def _read_members(tarball: Path) -> dict[str, str]:
    data = tarball.read_bytes()
    if _integrity(data) != THREE_INTEGRITY:
        raise AssetError(f"{tarball}: SHA-512 differs from the pinned integrity of three@{THREE_VERSION}; "
                         "delete it to fetch it again")
    out: dict[str, str] = {}
    with tarfile.open(tarball, "r:gz") as tar:
        for key, member in _MEMBERS.items():
            fh = tar.extractfile(member)
            if fh is None:
                raise AssetError(f"{tarball}: has no {member}")
            out[key] = fh.read().decode("utf-8")
    return out


def three_sources(*, fetch: bool | None = None) -> ThreeSources:
    """The three.js files for the page, from the cache or fetched once (:func:`fetch_tarball`).

    Args:
        fetch: Fetch the tarball when it is not cached; ``None`` means yes unless the
            environment sets ``RCMSNAKE_NO_FETCH=1``.
    """
    if fetch is None:
        fetch = os.environ.get("RCMSNAKE_NO_FETCH", "") not in ("1", "true", "yes")
    tarball = _tarball_path()
    if not tarball.is_file():
        if not fetch:
            raise AssetError(
                f"three.js {THREE_VERSION} is not cached ({tarball}) and fetching is off "
                f"(RCMSNAKE_NO_FETCH): run '{_HOW_TO_GET}' once with network access"
            )
        fetch_tarball(tarball, version=THREE_VERSION, integrity=THREE_INTEGRITY)
    try:
        files = _read_members(tarball)
    except (OSError, tarfile.TarError, UnicodeDecodeError) as err:
        raise AssetError(f"{tarball}: unreadable three.js tarball ({err}); delete it to fetch it "
                         "again") from None
    for key, needle in (("module", CORE_IMPORT), ("orbit", THREE_IMPORT)):
        if needle not in files[key]:
            raise AssetError(f"{_MEMBERS[key]} of three@{THREE_VERSION} has no {needle!r} to link")
    return ThreeSources(THREE_VERSION, files["core"], files["module"], files["orbit"], files["license"],
                        tarball)


def main() -> int:
    """Fetch and check the three.js tarball; print where it is cached."""
    try:
        src = three_sources(fetch=True)
    except RcmSnakeError as err:
        print(f"rcmsnake: error: {err}", file=sys.stderr)
        return 2
    print(f"three.js {src.version} cached at {src.tarball}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
