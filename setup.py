"""The build step of the viewer's page (everything else is in pyproject.toml).

``neuralmls view`` serves a page bundled from ``web/`` (three.js and onnxruntime-web pinned
in ``web/package-lock.json``, bundled by esbuild) into ``neuralmls/view/static``, which the
wheel carries as package data, so an installed wheel needs no node. Building the wheel (or
any build_py) runs the bundler (``npm ci`` + ``node web/build.mjs``) when ``web/`` is here,
npm and node are on PATH and the bundle is missing or older than its sources. Without node
the bundle must be built first (``make web``): a non-editable build fails, saying so,
rather than ship a wheel whose ``view`` cannot work.
"""

import shutil
import subprocess
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent
WEB = ROOT / "web"
STAMP = ROOT / "neuralmls" / "view" / "static" / "build.json"


def _stale():
    if not STAMP.exists():
        return True
    sources = [WEB / "package.json", WEB / "package-lock.json", WEB / "build.mjs",
               *(WEB / "src").glob("*")]
    built = STAMP.stat().st_mtime
    return any(p.exists() and p.stat().st_mtime > built for p in sources)


def build_page(required=True):
    if not WEB.is_dir() or not _stale():
        return
    npm, node = shutil.which("npm"), shutil.which("node")
    if npm and node:
        subprocess.run([npm, "ci", "--no-audit", "--no-fund", "--ignore-scripts"], cwd=WEB, check=True)
        subprocess.run([node, "build.mjs"], cwd=WEB, check=True)
    elif required and not STAMP.exists():
        raise SystemExit("neuralmls: the viewer's page (web/) is not built and node/npm are "
                         "not on PATH: run `make web` where node is installed first")


class BuildPy(build_py):
    def run(self):
        build_page(required=not getattr(self, "editable_mode", False))
        super().run()


setup(cmdclass={"build_py": BuildPy})
