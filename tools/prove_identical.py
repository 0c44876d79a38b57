"""Prove that two revisions write the same bytes: every shared asset and deformation in
../shared/data, deformed by the CLI of a base revision and of another one (default HEAD),
on this machine with the same Python and the same compiled kernels, then compared by
sha256.

    .venv/bin/python tools/prove_identical.py --base 361e690 [--head HEAD] [--work DIR]
        [--data ../shared/data] [--steps 40] [--bench [ROUNDS]]

Each revision is taken with ``git archive`` (committed code only) and installed with
``pip install --no-deps --no-build-isolation --target`` into its own folder, then run with
PYTHONPATH pointing at that folder (the runner checks that ``neuralmls`` is imported from
there). The rigs are trained once (by the base revision; kept in the work folder) and used
by both. The inputs in other formats (ASCII and binary PLY, .xyz with normals, .glb and
.gltf) are made once from each OBJ with trimesh/pygltflib, and a four times subdivided
teapot as OBJ, ASCII PLY and .xyz of more than 16 MiB each (the compiled readers' and
writers' path; there the weight engine is pinned, as "auto" measures which is faster on
large queries and so is not the same from run to run). USD stages are deformed as
override layers and flattened, and animated (``--animate``). Exit 0 when every output
(and every exit code) is the same, 1 otherwise. ``--bench [ROUNDS]`` also runs a quick
``neuralmls bench`` of both revisions ROUNDS times (default 3), alternating which goes
first, and prints for each figure the best of its rounds, head against base (> 1: head
slower). The reference implementations in the bench (numpy + SVD MLS, torch MLS) are the
same code in both revisions: their ratios show how large the machine's noise is.
"""

import argparse
import hashlib
import json
import os
import shutil
import statistics
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

RUNNER = r"""
import json, sys, traceback
import neuralmls
site = sys.argv[3]
if not neuralmls.__file__.startswith(site):
    sys.exit(f"neuralmls imported from {neuralmls.__file__}, not {site}")
from neuralmls.cli import main
jobs = json.load(open(sys.argv[1]))
codes = {}
for job in jobs:
    try:
        codes[job["id"]] = main(job["argv"])
    except SystemExit as exc:
        codes[job["id"]] = exc.code
    except Exception:
        codes[job["id"]] = "crash: " + traceback.format_exc().splitlines()[-1]
json.dump(codes, open(sys.argv[2], "w"), indent=1)
"""


def run(cmd, **kw):
    return subprocess.run(cmd, check=True, **kw)


def install(rev, work):
    """The folder holding revision ``rev`` installed (cached by its commit)."""
    sha = run(["git", "-C", str(ROOT), "rev-parse", rev], capture_output=True,
              text=True).stdout.strip()
    site = work / f"site-{sha[:12]}"
    if (site / ".installed").exists():
        return sha, site
    src = work / f"src-{sha[:12]}"
    shutil.rmtree(src, ignore_errors=True)
    shutil.rmtree(site, ignore_errors=True)
    src.mkdir(parents=True)
    archive = work / f"{sha[:12]}.tar"
    run(["git", "-C", str(ROOT), "archive", "-o", str(archive), sha])
    with tarfile.open(archive) as tar:
        tar.extractall(src)
    archive.unlink()
    run([sys.executable, "-m", "pip", "install", "-q", "--disable-pip-version-check",
         "--no-deps", "--no-build-isolation", "--target", str(site), str(src)])
    (site / ".installed").write_text(sha)
    return sha, site


def cli(site, argv, **kw):
    """The CLI of the revision installed in ``site`` (run from the site's parent folder:
    ``python -c`` puts its working folder first on the path, and a checkout's ``neuralmls/``
    there would shadow the site)."""
    env = dict(os.environ, PYTHONPATH=str(site))
    code = "import sys; from neuralmls.cli import main; sys.exit(main(sys.argv[1:]))"
    return subprocess.run([sys.executable, "-c", code, *argv], env=env, cwd=site.parent, **kw)


def train_rigs(site, data, work, steps):
    """{name: (rig, asset, control points)} trained once by ``site``'s revision."""
    rigs, folder = {}, work / "rigs"
    folder.mkdir(exist_ok=True)
    shapes = sorted(p for p in (data / "shapes").iterdir() if (p / "model.obj").exists())
    todo = [(s.name, s / "model.obj", s / "control_points.json") for s in shapes]
    sedan = data / "usd/mini_car_kit/assets/vehicles/sedan/asset/sedanFullAsset.usda"
    if sedan.exists():
        todo.append(("sedan", sedan, ROOT / "tests/data/sedan_control_points.json"))
    for name, asset, cps in todo:
        rig = folder / f"{name}.rig"
        if not rig.exists():
            print(f"training {name} ({steps} steps)", flush=True)
            cli(site, ["train", str(asset), "-c", str(cps), "-o", str(rig), "--steps",
                       str(steps), "-q"], check=True)
        rigs[name] = (rig, asset, cps)
    return rigs


def derived_inputs(obj, folder):
    """The OBJ as ASCII and binary PLY, .xyz with normals, .glb and .gltf (made once)."""
    import numpy as np
    import trimesh
    folder.mkdir(parents=True, exist_ok=True)
    out = {k: folder / f"model{k}" for k in ("_ascii.ply", "_binary.ply", ".xyz", ".glb",
                                                 ".gltf")}
    if all(p.exists() for p in out.values()):
        return list(out.values())
    mesh = trimesh.load(obj, force="mesh", process=False)
    out["_ascii.ply"].write_bytes(trimesh.exchange.ply.export_ply(mesh, encoding="ascii"))
    out["_binary.ply"].write_bytes(trimesh.exchange.ply.export_ply(mesh, encoding="binary"))
    rows = np.hstack([mesh.vertices, mesh.vertex_normals])
    out[".xyz"].write_text("".join("%.9g %.9g %.9g %.7g %.7g %.7g\n" % tuple(r)
                                   for r in rows.tolist()))
    plain = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)  # no textures
    out[".glb"].write_bytes(trimesh.exchange.gltf.export_glb(plain))
    from pygltflib import GLTF2, BufferFormat
    doc = GLTF2().load(str(out[".glb"]))
    doc.convert_buffers(BufferFormat.DATAURI)
    doc.save(str(out[".gltf"]))
    return list(out.values())


def large_inputs(obj, folder):
    """The OBJ subdivided four times (~330k points) as OBJ, ASCII PLY and .xyz: files of
    more than 16 MiB, which the compiled readers and writers take (the kernels' path)."""
    import trimesh
    folder.mkdir(parents=True, exist_ok=True)
    out = [folder / f"large{s}" for s in (".obj", ".ply", ".xyz")]
    if all(p.exists() for p in out):
        return out
    mesh = trimesh.load(obj, force="mesh", process=False)
    v, f = mesh.vertices, mesh.faces
    for _ in range(4):
        v, f = trimesh.remesh.subdivide(v, f)
    big = trimesh.Trimesh(v, f, process=False)
    normals = big.vertex_normals
    with open(out[0], "w") as fh:
        fh.write("".join("v %.9g %.9g %.9g\n" % tuple(r) for r in v.tolist()))
        fh.write("".join("vn %.7g %.7g %.7g\n" % tuple(r) for r in normals.tolist()))
        fh.write("".join("f %d//%d %d//%d %d//%d\n" % (a, a, b, b, c, c)
                         for a, b, c in (f + 1).tolist()))
    out[1].write_bytes(trimesh.exchange.ply.export_ply(big, encoding="ascii",
                                                       vertex_normal=True))
    out[2].write_text("".join("%.9g %.9g %.9g %.7g %.7g %.7g\n" % (*p, *n)
                              for p, n in zip(v.tolist(), normals.tolist(), strict=True)))
    return out


def deformations(cps):
    return [d["name"] for d in json.loads(Path(cps).read_text()).get("deformations", [])]


def jobs_for(rigs, data, work):
    """[{"id", "argv", "output"}] relative to an output folder placeholder ``{out}``."""
    jobs = []

    def add(ident, rig, asset, spec, suffix, *extra):
        jobs.append({"id": ident, "argv": ["deform", str(rig), str(asset), "-d", spec, "-o",
                                            "{out}/" + ident + suffix, "-q", *extra],
                     "output": ident + suffix})
    for name, (rig, asset, cps) in rigs.items():
        names = deformations(cps)
        if name == "sedan":
            for d in names:
                add(f"sedan-{d}", rig, asset, f"{cps}:{d}", ".usda")
                add(f"sedan-{d}-flat", rig, asset, f"{cps}:{d}", ".usda", "--flatten")
            anim = work / "sedan_anim.json"
            anim.write_text(json.dumps({"deformations": [
                {"name": "rest", "time": 1, "offsets": {}},
                {"name": "up", "time": 24, "offsets": {"roof": [0, 40, 0]}}]}))
            add("sedan-animate", rig, asset, str(anim), ".usda", "--animate")
            continue
        for d in names:
            add(f"{name}-{d}", rig, asset, f"{cps}:{d}", ".obj")
        for src in derived_inputs(asset, work / "inputs" / name):
            add(f"{name}-{names[0]}-{src.name.replace('.', '_')}", rig, src,
                f"{cps}:{names[0]}", src.suffix)
    teapot = rigs.get("teapot")
    if teapot:
        rig, asset, cps = teapot
        # the weight engine pinned: "auto" measures both engines on a large query and takes
        # the faster (piecewise with its fastest box size), which differs from run to run
        # in the last bits of the weights
        for src in large_inputs(asset, work / "inputs" / "large"):
            for engine in ("onnxruntime", "piecewise"):
                add(f"large-{src.name.replace('.', '_')}-{engine}", rig, src,
                    f"{cps}:{deformations(cps)[0]}", src.suffix, "--engine", engine)
        usd = [ROOT / "neuralmls/data/teapot/teapot.usda", data / "usd/teapot/Teapot.usd",
               data / "usd/teapot/DrawModes.usd"]
        for stage in (s for s in usd if s.exists()):
            for d in deformations(cps):
                add(f"usd-{stage.stem}-{d}", rig, stage, f"{cps}:{d}", ".usda")
            add(f"usd-{stage.stem}-flat", rig, stage, f"{cps}:{deformations(cps)[0]}",
                ".usdc", "--flatten")
    return jobs


def deform_all(site, jobs, out, work):
    out.mkdir(parents=True, exist_ok=True)
    concrete = [dict(j, argv=[a.replace("{out}", str(out)) for a in j["argv"]]) for j in jobs]
    spec, codes = work / f"jobs-{out.name}.json", work / f"codes-{out.name}.json"
    spec.write_text(json.dumps(concrete))
    env = dict(os.environ, PYTHONPATH=str(site))
    subprocess.run([sys.executable, "-c", RUNNER, str(spec), str(codes), str(site)], env=env,
                   cwd=site.parent, check=True)
    codes = json.loads(codes.read_text())
    result = {}
    for j in jobs:
        path = out / j["output"]
        digest = hashlib.sha256(path.read_bytes()).hexdigest() if path.exists() else None
        result[j["id"]] = {"code": codes.get(j["id"]), "sha256": digest}
    # every file written (material copies, buffers, ...), not only the outputs named
    files = {str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest()
             for p in sorted(out.rglob("*")) if p.is_file()}
    return result, files


def bench(site, work, tag, rig):
    """A quick ``neuralmls bench`` (a 4-times subdivided teapot, the file formats against
    their bytes, no memory, portable, view or shot runs) of one revision: its JSON report."""
    path = work / f"bench-{tag}.json"
    argv = ["bench", "--rig", str(rig), "--subdivisions", "4", "--memory-points", "0",
            "--portable-points", "0", "--files", "obj,ply,xyz,usd", "--anchor", "bytes",
            "-o", str(path), "-q"]
    usage = cli(site, ["bench", "--help"], capture_output=True, text=True).stdout
    argv += [flag for option in ("--view-points", "--shot-subdivisions") if option in usage
             for flag in (option, "0")]  # sections a revision may not have: left out
    cli(site, argv, check=True, stdout=subprocess.DEVNULL)
    return json.loads(path.read_text())


def timings(report, prefix=""):
    """{dotted key: number} of every number under a key ending in _s (seconds, or a rate
    where the key ends in per_s)."""
    out = {}
    if isinstance(report, dict):
        for k, v in report.items():
            key = f"{prefix}.{k}" if prefix else k
            if isinstance(v, (int, float)) and not isinstance(v, bool) and k.endswith("_s"):
                out[key] = float(v)
            else:
                out.update(timings(v, key))
    return out


REFERENCES = ("end_to_end.reference_s", "mls.numpy_svd_points_per_s",
              "mls.torch_reference_points_per_s")


def compare_bench(sites, work, rig, rounds):
    """Quick benches of base and head, ``rounds`` times, alternating which runs first:
    {figure: head / base of the best of its rounds} (> 1: head slower)."""
    runs = {"base": [], "head": []}
    for i in range(rounds):
        order = ("base", "head") if i % 2 == 0 else ("head", "base")
        for tag in order:
            runs[tag].append(timings(bench(sites[tag], work, f"{tag}-{i}", rig)))
            print(f"bench round {i + 1}/{rounds}: {tag} done", flush=True)
    shared = set.intersection(*(set(r) for r in runs["base"] + runs["head"]))
    ratios = {}
    for k in sorted(shared):
        rate = k.endswith("per_s")
        best = {t: (max if rate else min)(r[k] for r in runs[t]) for t in runs}
        if best["base"] > 0 and best["head"] > 0:
            ratios[k] = best["base"] / best["head"] if rate else best["head"] / best["base"]
    return ratios


def _rounds(text):
    rounds = int(text)
    if rounds < 1:
        raise argparse.ArgumentTypeError("ROUNDS must be at least 1")
    return rounds


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default="361e690")
    ap.add_argument("--head", default="HEAD")
    ap.add_argument("--work", default=None, help="work folder (kept; default: a temp one)")
    ap.add_argument("--data", default=str(ROOT.parent / "shared/data"))
    ap.add_argument("--steps", type=int, default=40, help="training steps of the rigs")
    ap.add_argument("--bench", type=_rounds, nargs="?", const=3, default=0, metavar="ROUNDS",
                    help="also compare quick benches, ROUNDS of each revision (default 3)")
    args = ap.parse_args(argv)
    data = Path(args.data)
    if not (data / "shapes").is_dir():
        sys.exit(f"prove_identical: no shared data at {data}")
    work = Path(args.work or tempfile.mkdtemp(prefix="prove_identical_")).resolve()
    work.mkdir(parents=True, exist_ok=True)
    base_sha, base_site = install(args.base, work)
    head_sha, head_site = install(args.head, work)
    print(f"base {base_sha[:12]}  head {head_sha[:12]}  work {work}", flush=True)
    rigs = train_rigs(base_site, data, work, args.steps)
    jobs = jobs_for(rigs, data, work)
    results = {}
    for tag, site in (("base", base_site), ("head", head_site)):
        out = work / f"out-{tag}"
        shutil.rmtree(out, ignore_errors=True)
        print(f"deforming {len(jobs)} outputs with {tag}", flush=True)
        results[tag] = deform_all(site, jobs, out, work)
    files = {tag: results[tag][1] for tag in results}
    results = {tag: results[tag][0] for tag in results}
    assert len(results["base"]) == len(jobs), "job ids must be unique"
    differ = [j for j in results["base"] if results["base"][j] != results["head"][j]]
    differ += [f"file {f}" for f in sorted(set(files["base"]) | set(files["head"]))
               if files["base"].get(f) != files["head"].get(f)]
    failed = [j for j, r in results["base"].items() if r["code"] != 0]
    for j in sorted(results["base"]):
        b, h = results["base"][j], results["head"][j]
        mark = "same" if b == h else "DIFFERENT"
        print(f"{mark:9} {j:48} exit {b['code']}/{h['code']} {str(b['sha256'])[:16]}")
    for d in differ:
        if d.startswith("file "):
            print(f"DIFFERENT {d}")
    (work / "proof.json").write_text(json.dumps({"base": base_sha, "head": head_sha,
                                                 "results": results, "files": files}, indent=1))
    print(f"{len(jobs)} jobs, {len(files['base'])} files written by base, "
          f"{len(files['head'])} by head: {len(differ)} difference(s)"
          + (f"; {len(failed)} job(s) refused by both" if failed else ""))
    if args.bench:
        ratios = compare_bench({"base": base_site, "head": head_site}, work,
                               rigs["teapot"][0], args.bench)
        for k, r in ratios.items():
            mark = "  (reference: the same code in both)" if k in REFERENCES else ""
            print(f"bench {k:60} x{r:.3f}{mark}")
        own = [r for k, r in ratios.items() if k not in REFERENCES]
        print(f"bench (> 1: head slower): median x{statistics.median(own):.3f} over {len(own)} "
              "figures; the "
              f"references x{', x'.join(f'{ratios[k]:.3f}' for k in REFERENCES if k in ratios)}"
              f"; load {os.getloadavg()[0]:.1f}")
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
