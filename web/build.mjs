// Build the page of `neuralmls view` into neuralmls/view/static (package data):
//   viewer.js   the page's code with three.js, bundled and minified by esbuild
//   worker.js   the page's workers (onnxruntime-web on a slice of the points), by esbuild
//   index.html  the page
//   ort/        onnxruntime-web's wasm build as npm ships it (ort.wasm.min.mjs, its
//               emscripten loader and .wasm), loaded by viewer.js at run time from the
//               same folder: threads need the loader as a file of its own (workers)
//   build.json  versions and the sha256 of every file (the Python side checks them)
// usage: node build.mjs [OUT]   (run `npm ci` first; nothing is fetched here)
import { build } from "esbuild";
import { createHash } from "node:crypto";
import fs from "node:fs";
import path from "node:path";
import { fileURLToPath } from "node:url";

const here = path.dirname(fileURLToPath(import.meta.url));
const out = path.resolve(process.argv[2] ?? path.join(here, "..", "neuralmls", "view", "static"));
const ortDist = path.join(here, "node_modules", "onnxruntime-web", "dist");
const ORT_FILES = ["ort.wasm.min.mjs", "ort-wasm-simd-threaded.mjs", "ort-wasm-simd-threaded.wasm"];
const version = (pkg) => JSON.parse(fs.readFileSync(path.join(here, "node_modules", pkg, "package.json"))).version;

const tmp = out + ".tmp";
fs.rmSync(tmp, { recursive: true, force: true });
fs.mkdirSync(path.join(tmp, "ort"), { recursive: true });
await build({
  entryPoints: [path.join(here, "src", "main.js")],
  bundle: true, minify: true, format: "esm", target: "es2022", legalComments: "eof",
  outfile: path.join(tmp, "viewer.js"), logLevel: "warning",
});
await build({
  entryPoints: [path.join(here, "src", "worker.js")],
  bundle: true, minify: true, format: "esm", target: "es2022", legalComments: "eof",
  outfile: path.join(tmp, "worker.js"), logLevel: "warning",
});
fs.copyFileSync(path.join(here, "src", "index.html"), path.join(tmp, "index.html"));
for (const f of ORT_FILES) fs.copyFileSync(path.join(ortDist, f), path.join(tmp, "ort", f));
const files = {};
for (const rel of ["index.html", "viewer.js", "worker.js", ...ORT_FILES.map((f) => "ort/" + f)]) {
  files[rel] = createHash("sha256").update(fs.readFileSync(path.join(tmp, rel))).digest("hex");
}
fs.writeFileSync(path.join(tmp, "build.json"), JSON.stringify({
  three: version("three"), "onnxruntime-web": version("onnxruntime-web"),
  esbuild: version("esbuild"), files }, null, 2) + "\n");
fs.rmSync(out, { recursive: true, force: true });
fs.renameSync(tmp, out);
console.log(`built ${out}: ${Object.keys(files).length} files`);
