"""Build step for the one compiled module, plant/kernel.py (the plant's inner loop), with mypyc.

Everything else is in pyproject.toml. The compiled module is optional: when mypyc or a C compiler is missing,
or the build of the extension fails, the package installs as pure Python and runs the same file interpreted
(``plant.kernel.COMPILED`` says which). ``HIL_PURE_PYTHON=1`` at install time skips the build.
"""

from __future__ import annotations

import os
import sys

from setuptools import setup
from setuptools.command.build_ext import build_ext

COMPILED_MODULES = ["plant/kernel.py"]


class OptionalBuildExt(build_ext):
    """build_ext that warns and carries on without the extension when it cannot be built."""

    def run(self) -> None:
        try:
            super().run()
        except Exception as err:  # noqa: BLE001 - any failure of the optional build means: stay pure Python
            _warn(f"building the compiled plant kernel failed ({err}); installing it as pure Python")

    def build_extension(self, ext: object) -> None:
        try:
            super().build_extension(ext)  # type: ignore[arg-type]
        except Exception as err:  # noqa: BLE001
            _warn(f"compiling {getattr(ext, 'name', ext)} failed ({err}); it runs as pure Python")


def _warn(text: str) -> None:
    print(f"brake-hil: warning: {text}", file=sys.stderr)


def _extensions() -> list[object]:
    if os.environ.get("HIL_PURE_PYTHON") == "1":
        _warn("HIL_PURE_PYTHON=1: the plant kernel is not compiled")
        return []
    try:
        from mypyc.build import mypycify
    except Exception as err:  # noqa: BLE001
        _warn(f"mypyc is not available ({err}); the plant kernel runs as pure Python")
        return []
    try:
        exts = mypycify(COMPILED_MODULES, opt_level="3", strip_asserts=False)
    except BaseException as err:  # noqa: BLE001 - mypyc exits through SystemExit on a type error
        _warn(f"mypyc could not translate {COMPILED_MODULES} ({err}); the plant kernel runs as pure Python")
        return []
    for ext in exts:
        # no fused multiply-add: the compiled loop must round exactly as the interpreted one does
        ext.extra_compile_args = [*(ext.extra_compile_args or []), "-ffp-contract=off"]
    return list(exts)


setup(ext_modules=_extensions(), cmdclass={"build_ext": OptionalBuildExt})
