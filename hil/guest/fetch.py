"""Install a user-mode Linux kernel that boots on this host, from Debian's archive, verified end to end.

Why not the distribution's own: Debian 12's ``user-mode-linux`` (Linux 6.1) and Debian 13's (6.12) stop at boot
with ``ptrace set fp regs failed, errno = 14`` on hosts whose CPUs have AMX (Sapphire Rapids and later): their
UML hands the host kernel an XSAVE buffer shorter than the CPU's, and the host refuses it. The kernel in Debian's
testing suite (UML 7.2 at the time of writing) sizes the buffer from the CPU and boots. It needs a newer C library
than Debian 12's, so this installs that suite's ``libc6`` beside it, private to the kernel (``patchelf`` points
the binary's interpreter and library path at it; nothing of the system is replaced).

The chain of trust is Debian's own: the suite's ``InRelease`` is checked with ``gpgv`` against the system's
``debian-archive-keyring``, the package index against the hash in ``InRelease``, each ``.deb`` against the hash in
the index. Anything that does not match stops the install with the reason; nothing half-installed is left.
"""

from __future__ import annotations

import hashlib
import io
import json
import lzma
import os
import platform
import shutil
import subprocess
import tarfile
import tempfile
import urllib.request
from collections.abc import Callable
from pathlib import Path

from hil.errors import HilError

__all__ = ["DEFAULT_MIRROR", "DEFAULT_SUITE", "KEYRING", "PACKAGES", "default_dir", "install"]

DEFAULT_MIRROR = "http://deb.debian.org/debian"
DEFAULT_SUITE = "testing"
KEYRING = Path("/usr/share/keyrings/debian-archive-keyring.gpg")
PACKAGES = ("user-mode-linux", "libc6")
_MAX_DOWNLOAD = 200 * 1024 * 1024


class FetchError(HilError):
    """The kernel could not be installed; the message says why and what to do."""


def default_dir() -> Path:
    """Where the kernel goes: ``$HIL_UML_DIR``, else ``$XDG_CACHE_HOME/hil/uml`` (``~/.cache/hil/uml``)."""
    if os.environ.get("HIL_UML_DIR"):
        return Path(os.environ["HIL_UML_DIR"])
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return cache / "hil" / "uml"


def _get(url: str, limit: int = _MAX_DOWNLOAD) -> bytes:
    try:
        with urllib.request.urlopen(url, timeout=60) as resp:  # noqa: S310 (http is Debian's; hashes checked)
            data: bytes = resp.read(limit + 1)
    except OSError as err:
        raise FetchError(f"{url}: cannot download ({err}); check the network or pass --mirror") from err
    if len(data) > limit:
        raise FetchError(f"{url}: larger than {limit >> 20} MiB; is the mirror right?")
    return data


def _verified_release(mirror: str, suite: str, work: Path) -> str:
    """The text of the suite's InRelease, after gpgv has checked its signature against Debian's keyring."""
    gpgv = shutil.which("gpgv")
    if gpgv is None or not KEYRING.exists():
        raise FetchError("gpgv and debian-archive-keyring are needed to check the download: "
                         "apt-get install gpgv debian-archive-keyring")
    signed = work / "InRelease"
    signed.write_bytes(_get(f"{mirror}/dists/{suite}/InRelease", 1 << 24))
    plain = work / "Release"
    res = subprocess.run([gpgv, "--keyring", str(KEYRING), "--output", str(plain), str(signed)],
                         capture_output=True, text=True)
    if res.returncode != 0:
        raise FetchError(f"{mirror}/dists/{suite}/InRelease: bad or unknown signature "
                         f"({res.stderr.strip().splitlines()[-1] if res.stderr.strip() else res.returncode})")
    return plain.read_text()


def expired_note(release: str, where: str, now: float | None = None) -> str | None:
    """A warning when the signed Release is past its Valid-Until, else None.

    Not a refusal: snapshot and frozen mirrors (the project's CI machines reach one) serve an old, correctly
    signed Release whose Valid-Until has passed, as apt's ``Check-Valid-Until=false`` users know. The signature
    and every hash are still checked; what an expired Release cannot rule out is being held back on old
    packages, and the warning says so."""
    import email.utils
    import time

    for line in release.splitlines():
        if line.startswith("Valid-Until:"):
            try:
                until = email.utils.parsedate_to_datetime(line.partition(":")[2].strip()).timestamp()
            except (TypeError, ValueError):
                return f"{where}: unreadable {line.strip()}"
            if until < (time.time() if now is None else now):
                return (f"note: {where} is past its {line.strip()} (a snapshot mirror?); its signature and hashes are "
                        "checked, but it may hold back newer packages")
            return None
    return None


def _hash_of(release: str, name: str) -> str:
    in_sha = False
    for line in release.splitlines():
        if not line.startswith(" "):
            in_sha = line.startswith("SHA256:")
            continue
        if in_sha:
            digest, _size, path = line.split()
            if path == name:
                return digest
    raise FetchError(f"the suite's Release lists no {name}; is this an amd64 Debian mirror?")


def _stanzas(index: str, wanted: tuple[str, ...]) -> dict[str, dict[str, str]]:
    found: dict[str, dict[str, str]] = {}
    for block in index.split("\n\n"):
        fields: dict[str, str] = {}
        for line in block.splitlines():
            if line and not line[0].isspace() and ":" in line:
                key, _, value = line.partition(":")
                fields[key] = value.strip()
        name = fields.get("Package")
        if name in wanted and name not in found:
            found[name] = fields
    missing = [w for w in wanted if w not in found]
    if missing:
        raise FetchError(f"the suite has no {', '.join(missing)} for amd64")
    return found


def _deb_data(deb: bytes) -> tarfile.TarFile:
    """The data member of a .deb (an ar archive), opened as a tar file."""
    if not deb.startswith(b"!<arch>\n"):
        raise FetchError("downloaded package is not a Debian archive")
    pos = 8
    while pos + 60 <= len(deb):
        header = deb[pos:pos + 60]
        name = header[:16].decode().strip().rstrip("/")
        size = int(header[48:58].decode().strip())
        body = deb[pos + 60:pos + 60 + size]
        if name.startswith("data.tar"):
            try:
                return tarfile.open(fileobj=io.BytesIO(body), mode="r:*")
            except (tarfile.TarError, ValueError, EOFError, lzma.LZMAError) as err:
                raise FetchError(f"the package's {name} cannot be read here ({err}); try another --suite") from err
        pos += 60 + size + (size & 1)
    raise FetchError("downloaded package has no data.tar member")


def _extract(tar: tarfile.TarFile, prefix: str, dest: Path) -> None:
    for member in tar.getmembers():
        name = member.name.lstrip("./")
        if not (name == prefix or name.startswith(prefix + "/")) or not (member.isfile() or member.issym()):
            continue
        rel = name[len(prefix):].lstrip("/")
        target = dest / rel
        if ".." in Path(rel).parts:
            raise FetchError(f"package member {member.name} leaves the install directory")
        target.parent.mkdir(parents=True, exist_ok=True)
        root = dest if rel else dest.parent  # a directory extracted into dest, or one file extracted as dest
        if not target.parent.resolve().is_relative_to(root.resolve()):
            raise FetchError(f"package member {member.name} leaves the install directory (through a link)")
        if member.issym():
            if Path(member.linkname).is_absolute() or ".." in Path(member.linkname).parts:
                raise FetchError(f"package link {member.name} -> {member.linkname} points outside the package")
            target.unlink(missing_ok=True)
            target.symlink_to(member.linkname)
        else:
            src = tar.extractfile(member)
            assert src is not None
            target.write_bytes(src.read())
            target.chmod(member.mode & 0o755)


def install(dest: Path | None = None, *, suite: str = DEFAULT_SUITE, mirror: str = DEFAULT_MIRROR,
            say: Callable[[str], None] = print) -> Path:
    """Install the kernel, its CAN modules and its C library under ``dest``; return the kernel's path.

    Layout: ``linux.uml``, ``lib/`` (``ld-linux-x86-64.so.2``, ``libc.so.6``), ``modules/<version>/kernel/...``
    and ``installed.json`` (suite, package versions, hashes). Re-running replaces a previous install whole.
    """
    if platform.machine() != "x86_64":
        raise FetchError(f"user-mode Linux is fetched for x86_64 only, not {platform.machine()}")
    patchelf = shutil.which("patchelf")
    if patchelf is None:
        raise FetchError("patchelf is needed to point the kernel at its own C library: apt-get install patchelf")
    dest = Path(dest or default_dir())
    dest.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="hil-uml-", dir=dest.parent) as tmp:
        work = Path(tmp)
        say(f"checking {mirror}/dists/{suite}/InRelease")
        release = _verified_release(mirror, suite, work)
        note = expired_note(release, f"{mirror}/dists/{suite}/InRelease")
        if note:
            say(note)
        index_name = "main/binary-amd64/Packages.xz"
        index_xz = _get(f"{mirror}/dists/{suite}/{index_name}")
        if hashlib.sha256(index_xz).hexdigest() != _hash_of(release, index_name):
            raise FetchError(f"{index_name}: hash differs from the signed Release; try again or another mirror")
        stanzas = _stanzas(lzma.decompress(index_xz).decode("utf-8", "replace"), PACKAGES)
        staged = work / "staged"
        record = {"suite": suite, "mirror": mirror, "packages": {}}
        for name in PACKAGES:
            st = stanzas[name]
            say(f"downloading {name} {st['Version']}")
            deb = _get(f"{mirror}/{st['Filename']}")
            digest = hashlib.sha256(deb).hexdigest()
            if digest != st.get("SHA256"):
                raise FetchError(f"{st['Filename']}: hash differs from the signed index; try again")
            record["packages"][name] = {"version": st["Version"], "sha256": digest}  # type: ignore[index]
            with _deb_data(deb) as tar:
                if name == "user-mode-linux":
                    _extract(tar, "usr/bin/linux.uml", staged / "linux.uml")
                    _extract(tar, "usr/lib/uml/modules", staged / "modules")
                else:
                    for lib in ("ld-linux-x86-64.so.2", "libc.so.6"):
                        _extract(tar, f"usr/lib/x86_64-linux-gnu/{lib}", staged / "lib" / lib)
        kernel = staged / "linux.uml"
        # the paths written into the binary are the final ones
        res = subprocess.run([patchelf, "--set-interpreter", str(dest / "lib" / "ld-linux-x86-64.so.2"),
                              "--set-rpath", str(dest / "lib"), str(kernel)], capture_output=True, text=True)
        if res.returncode != 0:
            raise FetchError(f"patchelf failed: {res.stderr.strip()}")
        (staged / "installed.json").write_text(json.dumps(record, indent=2) + "\n")
        if dest.exists():
            if any(dest.iterdir()) and not (dest / "installed.json").exists():
                raise FetchError(f"{dest} exists and is not a kernel `hil guest setup` installed; give an empty "
                                 "or new --dir (nothing was changed)")
            shutil.rmtree(dest)
        staged.rename(dest)
    say(f"installed {dest / 'linux.uml'}")
    return dest / "linux.uml"
