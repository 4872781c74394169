"""The user-mode Linux harness without a real guest: fake kernels for its failure paths, the Debian fetch's
parsing and checks, and the vcan tier's skip and required modes."""

from __future__ import annotations

import hashlib
import io
import os
import tarfile
from pathlib import Path

import pytest

from hil.guest import fetch, uml

FAKE = """#!/bin/sh
# a stand-in for linux.uml: --version, then whatever MODE says
if [ "$1" = "--version" ]; then echo 7.2.7; exit 0; fi
for a in "$@"; do case "$a" in init=*) INIT="${a#init=}";; esac; done
RC=$(sed -n 's/^echo "$?" > \\(.*\\)$/\\1/p' "$INIT")
OUT=$(sed -n 's/^cd .* > \\(.*\\) 2>&1$/\\1/p' "$INIT")
echo "Linux version 7.2.7 (the console, not the command)"
case "{mode}" in
  ok) printf 'hello from the guest\\r\\n\\377' > "$OUT"; echo 0 > "$RC"; echo "Powering off.";;
  status) echo 3 > "$RC";;
  panic) echo "userspace - ptrace set fp regs failed, errno = 14";;
  die) echo "Kernel panic - not syncing";;
  hang) sleep 60;;
esac
"""


def _kernel(tmp_path: Path, mode: str) -> uml.Kernel:
    path = tmp_path / f"linux-{mode}.uml"
    path.write_text(FAKE.replace("{mode}", mode))
    path.chmod(0o755)
    mods = tmp_path / "modules" / "7.2.7"
    for m in uml.CAN_MODULES:
        (mods / "kernel" / m).parent.mkdir(parents=True, exist_ok=True)
        (mods / "kernel" / m).write_bytes(b"")
    found = uml.kernel_at(path)
    assert found is not None and found.version == "7.2.7" and found.modules == mods
    return found


def test_the_command_status_and_its_output_byte_for_byte_come_back(tmp_path: Path) -> None:
    chunks: list[bytes] = []
    res = uml.run(["true"], kernel=_kernel(tmp_path, "ok"), check_kernel=False, echo=chunks.append)
    assert res.returncode == 0 and b"".join(chunks) == b"hello from the guest\r\n\xff"  # no console noise
    assert "Linux version" not in res.output
    assert uml.run(["false"], kernel=_kernel(tmp_path, "status"), check_kernel=False).returncode == 3


@pytest.mark.parametrize(("mode", "says"), [
    ("panic", "panics at boot on this CPU (ptrace set fp regs failed); run `hil guest setup`"),
    ("die", "the guest stopped before the command finished; last output: "),
])
def test_a_guest_that_cannot_run_the_command_says_why(tmp_path: Path, mode: str, says: str) -> None:
    with pytest.raises(uml.GuestError) as err:
        uml.run(["true"], kernel=_kernel(tmp_path, mode), check_kernel=False)
    assert says in str(err.value)


def test_a_guest_past_its_timeout_is_killed_with_what_it_started(tmp_path: Path) -> None:
    with pytest.raises(uml.GuestError, match="ran past 1 s and was killed"):
        uml.run(["true"], kernel=_kernel(tmp_path, "hang"), check_kernel=False, timeout=1.0)


@pytest.mark.parametrize(("kw", "says"), [({"timeout": float("nan")}, "timeout nan"),
                                          ({"timeout": float("inf")}, "timeout inf"),
                                          ({"mem": "abc"}, "mem 'abc'"), ({"mem": "999T"}, "mem '999T'"),
                                          ({"mem": "1M"}, "64M..64G")])
def test_bad_guest_options_are_refused_before_boot(tmp_path: Path, kw: dict[str, object], says: str) -> None:
    with pytest.raises(uml.GuestError, match=says.replace("(", r"\(")):
        uml.run(["true"], kernel=_kernel(tmp_path, "hang"), check_kernel=False, **kw)  # type: ignore[arg-type]


def test_the_init_script_quotes_what_it_is_given(tmp_path: Path) -> None:
    kernel = _kernel(tmp_path, "ok")
    seen: dict[str, str] = {}
    orig = uml.subprocess.Popen

    def spy(cmd: list[str], *a: object, **kw: object) -> object:
        init = next(x.removeprefix("init=") for x in cmd if x.startswith("init="))
        seen["init"] = Path(init).read_text()
        return orig(cmd, *a, **kw)  # type: ignore[call-overload]

    uml.subprocess.Popen = spy  # type: ignore[assignment]
    try:
        uml.run(["echo", "a b; rm -rf /"], kernel=kernel, check_kernel=False, env={"X": "$(reboot)", "1BAD": "x"})
    finally:
        uml.subprocess.Popen = orig  # type: ignore[assignment]
    text = seen["init"]
    assert "'a b; rm -rf /'" in text and "export X='$(reboot)'" in text and "1BAD" not in text
    assert "export HIL_IN_GUEST=1" in text and "mtu 72" in text


def _deb(members: dict[str, bytes]) -> bytes:
    data = io.BytesIO()
    with tarfile.open(fileobj=data, mode="w:xz") as tar:
        for name, body in members.items():
            info = tarfile.TarInfo(name)
            info.size = len(body)
            info.mode = 0o755
            tar.addfile(info, io.BytesIO(body))
    out = b"!<arch>\n"
    for name, body in (("debian-binary", b"2.0\n"), ("data.tar.xz", data.getvalue())):
        out += f"{name + '/':<16}{0:<12}{0:<6}{0:<6}{100644:<8}{len(body):<10}`\n".encode() + body
        out += b"\n" if len(body) % 2 else b""
    return out


def test_a_package_is_unpacked_and_a_path_out_of_it_refused(tmp_path: Path) -> None:
    deb = _deb({"./usr/bin/linux.uml": b"KERNEL", "./usr/lib/uml/modules/7.2.7/kernel/net/can/can.ko": b"M"})
    with fetch._deb_data(deb) as tar:  # noqa: SLF001
        fetch._extract(tar, "usr/bin/linux.uml", tmp_path / "linux.uml")  # noqa: SLF001
        fetch._extract(tar, "usr/lib/uml/modules", tmp_path / "modules")  # noqa: SLF001
    assert (tmp_path / "linux.uml").read_bytes() == b"KERNEL"
    assert (tmp_path / "modules" / "7.2.7" / "kernel" / "net" / "can" / "can.ko").read_bytes() == b"M"
    evil = _deb({"./usr/lib/uml/modules/../../../../etc/x": b"!"})
    with fetch._deb_data(evil) as tar, pytest.raises(fetch.FetchError, match="leaves the install directory"):  # noqa: SLF001
        fetch._extract(tar, "usr/lib/uml/modules", tmp_path / "m2")  # noqa: SLF001
    with pytest.raises(fetch.FetchError, match="not a Debian archive"):
        fetch._deb_data(b"<html>")  # noqa: SLF001


def test_the_index_is_read_and_its_hash_taken_from_the_signed_release() -> None:
    index = ("Package: libc6\nVersion: 2.43-7\nFilename: pool/libc6.deb\nSHA256: ab\n\n"
             "Package: user-mode-linux\nVersion: 7.2um1\nFilename: pool/uml.deb\nSHA256: cd\n")
    st = fetch._stanzas(index, fetch.PACKAGES)  # noqa: SLF001
    assert st["user-mode-linux"]["Version"] == "7.2um1" and st["libc6"]["Filename"] == "pool/libc6.deb"
    with pytest.raises(fetch.FetchError, match="has no user-mode-linux"):
        fetch._stanzas("Package: libc6\n", fetch.PACKAGES)  # noqa: SLF001
    digest = hashlib.sha256(b"x").hexdigest()
    release = ("Suite: testing\nMD5Sum:\n 00 1 main/binary-amd64/Packages.xz\n"
               f"SHA256:\n {digest} 1 main/binary-amd64/Packages.xz\n")
    assert fetch._hash_of(release, "main/binary-amd64/Packages.xz") == digest  # noqa: SLF001
    with pytest.raises(fetch.FetchError, match="lists no main/binary-arm64"):
        fetch._hash_of(release, "main/binary-arm64/Packages.xz")  # noqa: SLF001


def test_setup_needs_patchelf_and_says_so(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(fetch.shutil, "which", lambda name: None)
    with pytest.raises(fetch.FetchError, match="apt-get install patchelf"):
        fetch.install(tmp_path / "uml", say=lambda s: None)
    assert not (tmp_path / "uml").exists()


INNER = """
import pytest

@pytest.mark.vcan
def test_needs_vcan():
    pass
"""


@pytest.mark.skipif(Path("/sys/class/net/vcan0").exists(), reason="this host has vcan: the tier runs natively")
@pytest.mark.parametrize(("required", "outcome"), [("0", {"skipped": 1}), ("1", {"errors": 1})])
def test_the_tier_skips_with_the_reason_or_fails_where_it_is_required(pytester: pytest.Pytester, required: str,
                                                                     outcome: dict[str, int]) -> None:
    pytester.makeconftest('pytest_plugins = ["vcan_tier"]\n')
    pytester.makepyfile(INNER)
    pytester.makeini("[pytest]\nmarkers =\n    vcan: needs vcan\n")
    os.environ["HIL_VCAN_GUEST"] = "0"
    os.environ["HIL_VCAN_REQUIRED"] = required
    try:
        res = pytester.runpytest_inprocess("-rs", "-p", "no:cacheprovider")
    finally:
        del os.environ["HIL_VCAN_GUEST"], os.environ["HIL_VCAN_REQUIRED"]
    res.assert_outcomes(**outcome)
    res.stdout.fnmatch_lines(["*no vcan0/vcan1 here and HIL_VCAN_GUEST=0*"])


def test_setup_never_removes_a_directory_it_did_not_make(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # everything up to the final swap is faked; the swap must refuse a non-empty directory of someone else's
    work = tmp_path / "work"
    work.mkdir()
    (work / "thesis.tex").write_text("precious")
    monkeypatch.setattr(fetch.shutil, "which", lambda name: "/bin/true")
    monkeypatch.setattr(fetch, "_verified_release", lambda *a: "SHA256:\n x 1 main/binary-amd64/Packages.xz\n")
    monkeypatch.setattr(fetch, "_get", lambda url, limit=0: b"")
    monkeypatch.setattr(fetch, "_hash_of", lambda *a: hashlib.sha256(b"").hexdigest())
    index = "".join(f"Package: {p}\nVersion: 1\nFilename: pool/{p}.deb\nSHA256: {hashlib.sha256(b'').hexdigest()}\n\n"
                    for p in fetch.PACKAGES)
    monkeypatch.setattr(fetch.lzma, "decompress", lambda data: index.encode())
    monkeypatch.setattr(fetch, "_deb_data", lambda deb: tarfile.open(fileobj=io.BytesIO(_deb_tar()), mode="r:"))
    monkeypatch.setattr(fetch.subprocess, "run", lambda *a, **k: type("R", (), {"returncode": 0, "stderr": ""})())
    with pytest.raises(fetch.FetchError, match="is not a kernel `hil guest setup` installed"):
        fetch.install(work, say=lambda s: None)
    assert (work / "thesis.tex").read_text() == "precious"


def _deb_tar() -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:") as tar:
        info = tarfile.TarInfo("./usr/bin/linux.uml")
        info.size = 1
        tar.addfile(info, io.BytesIO(b"K"))
    return buf.getvalue()


def test_an_expired_release_is_said_not_refused() -> None:
    release = "Suite: testing\nValid-Until: Fri, 06 Nov 2026 08:08:01 UTC\n"
    assert fetch.expired_note(release, "R", now=1.8e9) is not None and "past its Valid-Until" in str(
        fetch.expired_note(release, "R", now=1.8e9))
    assert fetch.expired_note(release, "R", now=1.7e9) is None
    assert fetch.expired_note("Suite: stable\n", "R") is None
