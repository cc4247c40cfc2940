// A recorded trial as the live view's frames: the rows of its samples.csv read by column
// name (the header is the server's row layout, server/rows.py, as hello's `columns`), each
// made the frame an observer would have got at that tick, with q_r(t) from the `qr_x`,
// `qr_y` columns when the trial's reference moved. And the live view's error of a frame
// against q_r (the frame's own when it moves).

/**
 * The frames of a recorded trial, every `stride`-th row and the last one.
 * @param {object} summary  the trial's summary.json (its `scenario` and `metrics`)
 * @param {string} csv  the trial's samples.csv
 * @param {number} stride  rows per frame kept (>= 1)
 * @returns {object[]} frames: {t, z, u, q, eta, energy, qr?}; `qr` only with qr columns
 * @throws {Error} naming a column the header lacks
 */
export function recordedFrames(summary, csv, stride) {
  const lines = csv.trim().split("\n");
  const rows = lines.length - 1;
  if (rows < 1) return [];
  const col = new Map(lines[0].split(",").map((name, i) => [name, i]));
  const at = (name) => {
    const i = col.get(name);
    if (i === undefined) throw new Error(`samples.csv: no column ${JSON.stringify(name)}`);
    return i;
  };
  const sc = summary.scenario;
  const offsets = sc.robots.offsets;
  const s0 = summary.metrics?.s0 ?? 0;
  const qAt = Array.from({ length: sc.robots.count }, (_, i) => [at(`q${i + 1}_x`), at(`q${i + 1}_y`)]);
  const [t, zx, zy, ux, uy] = ["t", "z_x", "z_y", "uh_x", "uh_y"].map(at);
  const [sRob, sCh, w] = ["S_rob", "S_ch", "W"].map(at);
  const qr = col.has("qr_x") ? [at("qr_x"), at("qr_y")] : null;
  const toFrame = (line) => {
    const v = line.split(",").map(Number);
    const q = qAt.map(([x, y]) => [v[x], v[y]]);
    const frame = {
      t: v[t],
      z: [v[zx], v[zy]],
      u: [v[ux], v[uy]],
      q,
      eta: q.map((p, i) => [p[0] + offsets[i][0], p[1] + offsets[i][1]]),
      energy: { S_rob: v[sRob], S_ch: v[sCh], W: v[w], S0: s0 },
    };
    if (qr) frame.qr = [v[qr[0]], v[qr[1]]];
    return frame;
  };
  const out = [];
  const step = Math.max(1, Math.floor(stride));
  for (let r = 1; r <= rows; r += step) out.push(toFrame(lines[r]));
  out.push(toFrame(lines[rows]));
  return out;
}

/**
 * A frame's errors against q_r: [|z - q_r|, max_i |q_i - q_r|] (m), with q_r the frame's
 * `qr` when the reference moves, else `reference`; null without z, robots or a q_r.
 * @param {{z?: number[], q?: number[][], qr?: number[]}} frame
 * @param {number[]|null|undefined} reference
 * @returns {number[]|null}
 */
export function errors(frame, reference) {
  const ref = frame.qr ?? reference;
  if (!ref || !frame.z || !frame.q) return null;
  const ez = Math.hypot(frame.z[0] - ref[0], frame.z[1] - ref[1]);
  let eq = 0;
  for (const p of frame.q) eq = Math.max(eq, Math.hypot(p[0] - ref[0], p[1] - ref[1]));
  return [ez, eq];
}
