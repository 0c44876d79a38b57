// One worker of `neuralmls view`'s page: onnxruntime-web (one wasm thread) on a contiguous
// slice of the asset's points. The page splits the points over a few of these so that the
// per-point graphs run on every core; each point's result does not depend on the slice.
//
// Messages in: {id, op, args}; out: {id, ok, result | error}, and {progress: points done}
// while the network runs. Ops:
//   init     {ortUrl, wasmPaths, graphs: {key: bytes}, mode}: onnxruntime and the sessions
//            of the default mode's prepare and pose graphs (the wasm compile happens here)
//   load     {points, logits | null}: this slice; logits null: the network runs here
//   prepare  {temperature, mode}: the rig's weights at T and the rest part of MLS
//            (prepare_<mode>), kept for the poses
//   pose     {targets, mode, deformed?, linear?} -> {deformed, linear} (transferred both
//            ways: the arrays of the last pose come back to be filled again)
//   warm     {targets, mode, runs, ms}: poses run until `runs` or `ms` (see warm below)
//   getWeights -> {weights}: a copy of this slice's weights (the heat map)
let ort = null, graphs = {}, points = null, logits = null, weights = null, prepared = null;
let n = 0, k = 0;
let chunk = 4096, mlsChunk = 16384;
const sessions = {};

async function session(key) {
  if (!sessions[key]) {
    const bytes = graphs[key];
    if (!bytes) throw new Error(`the view holds no graph '${key}'`);
    sessions[key] = ort.InferenceSession.create(bytes, {
      // "basic" (constant folding): the MLS graphs are elementwise columns that the higher
      // levels do not speed up, and their session then takes about 2/3 as long to make
      executionProviders: ["wasm"], graphOptimizationLevel: "basic" });
  }
  return sessions[key];
}

const ops = {
  async init(a) {
    ort = await import(a.ortUrl);
    ort.env.wasm.wasmPaths = a.wasmPaths;
    ort.env.wasm.numThreads = 1; // the page's parallelism is its workers
    ort.env.logLevel = "error";
    graphs = a.graphs; k = a.k; chunk = a.chunk; mlsChunk = a.mlsChunk;
    await Promise.all([session(`prepare_${a.mode}`), session(`pose_${a.mode}`)]);
    return {};
  },

  async load(a) {
    points = a.points; n = points.length / 3;
    logits = a.logits;
    if (!logits) {
      const net = await session("weights");
      const one = new ort.Tensor("float32", Float32Array.of(1), []);
      logits = new Float32Array(n * k);
      for (let i = 0; i < n; i += chunk) {
        const m = Math.min(chunk, n - i);
        const res = await net.run({ points: new ort.Tensor("float32", points.subarray(3 * i, 3 * (i + m)), [m, 3]),
                                    temperature: one }, ["logits"]);
        logits.set(res.logits.data, i * k);
        postMessage({ progress: i + m });
      }
    }
    return {};
  },

  async prepare(a) {
    const graph = await session(`prepare_${a.mode}`);
    const t = new ort.Tensor("float32", Float32Array.of(a.temperature), []);
    let w = null, r = null, h = null, terms = null, m = 0;
    for (let i = 0; i < n; i += mlsChunk) {
      const c = Math.min(mlsChunk, n - i);
      const res = await graph.run({ points: new ort.Tensor("float32", points.subarray(3 * i, 3 * (i + c)), [c, 3]),
                                    logits: new ort.Tensor("float32", logits.subarray(k * i, k * (i + c)), [c, k]),
                                    temperature: t });
      if (!w) {
        m = res.terms.dims[1];
        w = new Float32Array(n * k); r = new Float32Array(n * k); h = new Float32Array(n * k);
        terms = new Float64Array(n * m);
      }
      w.set(res.weights.data, i * k); r.set(res.rest.data, i * k); h.set(res.onehot.data, i * k);
      terms.set(res.terms.data, i * m);
    }
    weights = w;
    prepared = { rest: r, onehot: h, terms, m };
    return {};
  },

  async pose(a) {
    if (!prepared) throw new Error("pose before prepare");
    const graph = await session(`pose_${a.mode}`);
    const { rest, onehot, terms, m: cols } = prepared;
    const targets = new ort.Tensor("float32", a.targets, [k, 3]);
    // the page hands back the arrays of the previous pose (transferred), to fill again
    const deformed = a.deformed?.length === 3 * n ? a.deformed : new Float32Array(3 * n);
    const linear = a.linear?.length === 9 * n ? a.linear : new Float32Array(9 * n);
    for (let i = 0; i < n; i += mlsChunk) {
      const m = Math.min(mlsChunk, n - i);
      const res = await graph.run({
        rest: new ort.Tensor("float32", rest.subarray(k * i, k * (i + m)), [m, k]),
        onehot: new ort.Tensor("float32", onehot.subarray(k * i, k * (i + m)), [m, k]),
        terms: new ort.Tensor("float64", terms.subarray(cols * i, cols * (i + m)), [m, cols]),
        targets });
      deformed.set(res.deformed.data, 3 * i);
      linear.set(res.linear.data, 9 * i);
    }
    return { result: { deformed, linear }, transfer: [deformed.buffer, linear.buffer] };
  },

  // the pose graph run as a pose runs, a few times: wasm code tiers up (V8 compiles hot
  // functions again, optimised) and onnxruntime plans its memory for these shapes, which
  // otherwise makes a user's first drags several times slower than the later ones
  async warm(a) {
    const t0 = performance.now();
    let runs = 0;
    while (runs < a.runs && performance.now() - t0 < a.ms) {
      await ops.pose(a);
      runs++;
    }
    return { result: { runs, ms: performance.now() - t0 } };
  },

  async getWeights() {
    const copy = weights.slice();
    return { result: { weights: copy }, transfer: [copy.buffer] };
  },
};

self.onmessage = async (e) => {
  const { id, op, args } = e.data;
  try {
    if (!Object.hasOwn(ops, op)) throw new Error(`unknown op ${op}`);
    const out = await ops[op](args ?? {});
    postMessage({ id, ok: true, result: out.result ?? null }, out.transfer ?? []);
  } catch (err) {
    postMessage({ id, ok: false, error: err && err.message ? err.message : String(err) });
  }
};
