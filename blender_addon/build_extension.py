"""Build the Blender extension zip: dist/neuralmls_blender-<version>.zip.

    python blender_addon/build_extension.py [--dist DIR] [--wheels DIR]

Bundles the wheels Blender's Python (3.11, Linux x86_64) needs and lacks: onnxruntime,
threadpoolctl (imported by the runtime) and this project (built with ``pip wheel --no-deps``).
numpy is Blender's own; onnxruntime's other requirements (flatbuffers, packaging, protobuf)
are not imported by onnxruntime's CPU inference and are not bundled. Wheels are downloaded
once into --wheels (default build/blender_wheels) and reused, so later builds work offline.
"""

import argparse
import re
import subprocess
import sys
import tempfile
import tomllib
import zipfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
ADDON_FILES = ("__init__.py", "state.py", "live.py", "properties.py", "operators.py", "training.py",
               "panel.py", "binding.py", "train_job.py")
SCRIPTS = ("build_extension.py", "bench_blender.py", "render_docs.py")  # not in the extension
TARGET = ["--only-binary=:all:", "--no-deps", "--python-version", "3.11", "--implementation", "cp",
          "--platform", "manylinux_2_27_x86_64", "--platform", "manylinux_2_28_x86_64",
          "--platform", "manylinux2014_x86_64"]
BUNDLED = ("onnxruntime", "threadpoolctl")


def third_party_wheels(cache):
    """Paths of the bundled third-party wheels, downloaded into ``cache`` when missing."""
    cache.mkdir(parents=True, exist_ok=True)
    found = {name: sorted(cache.glob(f"{name}-*.whl")) for name in BUNDLED}
    missing = [name for name, hits in found.items() if not hits]
    if missing:
        subprocess.run([sys.executable, "-m", "pip", "download", "--quiet", *TARGET,
                        "-d", str(cache), *missing], check=True)
        found = {name: sorted(cache.glob(f"{name}-*.whl")) for name in BUNDLED}
    return [hits[-1] for hits in found.values()]


def project_wheel(out):
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps",
                           "--no-build-isolation", "-w", str(out), str(ROOT)],
                          capture_output=True, text=True)
    if proc.returncode:  # setuptools' deprecation chatter is shown only when it fails
        sys.stderr.write(proc.stdout + proc.stderr)
        proc.check_returncode()
    return sorted(out.glob("neuralmls-*.whl"))[-1]


def build(dist, cache):
    unlisted = sorted({p.name for p in HERE.glob("*.py")} - set(ADDON_FILES) - set(SCRIPTS))
    if unlisted:  # a new module of the add-on would be missing from the extension
        raise SystemExit(f"build_extension: add {', '.join(unlisted)} to ADDON_FILES or SCRIPTS")
    manifest = (HERE / "blender_manifest.toml").read_text()
    version = tomllib.loads(manifest)["version"]
    with tempfile.TemporaryDirectory() as tmp:
        wheels = third_party_wheels(cache) + [project_wheel(Path(tmp))]
        listed = ", ".join(f'"./wheels/{w.name}"' for w in wheels)
        manifest = re.sub(r"^wheels = \[\]$", f"wheels = [{listed}]", manifest, flags=re.M)
        dist.mkdir(parents=True, exist_ok=True)
        out = dist / f"neuralmls_blender-{version}.zip"
        part = out.with_suffix(".zip.part")
        with zipfile.ZipFile(part, "w", zipfile.ZIP_DEFLATED) as z:
            z.writestr("blender_manifest.toml", manifest)
            for name in ADDON_FILES:
                z.write(HERE / name, name)
            for w in wheels:
                z.write(w, f"wheels/{w.name}", compress_type=zipfile.ZIP_STORED)
        part.replace(out)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dist", type=Path, default=ROOT / "dist")
    ap.add_argument("--wheels", type=Path, default=ROOT / "build" / "blender_wheels")
    args = ap.parse_args()
    print(build(args.dist, args.wheels))


if __name__ == "__main__":
    main()
