// Run exported portable graphs (neuralmls export) under onnxruntime-node: the same job
// file as portable_run.py (raw float32 points in, raw float32 deformed / linear out).
// usage: node portable_run.js <onnxruntime-node package folder> <export dir> <job.json>
const fs = require("fs");
const path = require("path");
const ort = require(path.resolve(process.argv[2]));
const folder = path.resolve(process.argv[3]);
const jobPath = path.resolve(process.argv[4]);

function readF32(file) {
  const buf = fs.readFileSync(file);
  return new Float32Array(buf.buffer.slice(buf.byteOffset, buf.byteOffset + buf.byteLength));
}

async function main() {
  const meta = JSON.parse(fs.readFileSync(path.join(folder, "portable.json")));
  const job = JSON.parse(fs.readFileSync(jobPath));
  const base = path.dirname(jobPath);
  const points = readF32(path.join(base, job.points));
  const n = points.length / 3;
  const k = meta.control_points.names.length;
  const chunk = meta.chunk_points;
  const sessions = {};
  const session = async (key) => (sessions[key] ??= await ort.InferenceSession.create(
    path.join(folder, meta.graphs[key].file)));
  let logits = null;
  for (const run of job.runs) {
    const targets = new ort.Tensor("float32", Float32Array.from(run.targets), [k, 3]);
    const t = new ort.Tensor("float32", Float32Array.of(run.temperature), []);
    const mls = run.graph.startsWith("mls_");
    if (mls && logits === null) {
      logits = new Float32Array(n * k);
      for (let i = 0; i < n; i += chunk) {
        const m = Math.min(chunk, n - i);
        const res = await (await session("weights")).run({
          points: new ort.Tensor("float32", points.subarray(3 * i, 3 * (i + m)), [m, 3]),
          temperature: new ort.Tensor("float32", Float32Array.of(1), [])});
        logits.set(res.logits.data, i * k);
      }
    }
    const out = new Float32Array(3 * n), lin = new Float32Array(9 * n);
    for (let i = 0; i < n; i += chunk) {
      const m = Math.min(chunk, n - i);
      const feed = {points: new ort.Tensor("float32", points.subarray(3 * i, 3 * (i + m)), [m, 3]),
                    targets, temperature: t};
      if (mls) feed.logits = new ort.Tensor("float32", logits.subarray(k * i, k * (i + m)), [m, k]);
      const res = await (await session(run.graph)).run(feed);
      out.set(res.deformed.data, 3 * i);
      lin.set(res.linear.data, 9 * i);
    }
    fs.writeFileSync(path.join(base, run.out), Buffer.from(out.buffer));
    fs.writeFileSync(path.join(base, run.linear), Buffer.from(lin.buffer));
  }
}

main().catch((e) => { console.error(String(e)); process.exit(2); });
