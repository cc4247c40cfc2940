// Renders small live time plots on a canvas: a few series against trial time, the whole
// trial so far, with labelled axes and a legend. Points are kept at most every `minDt`
// seconds, and drawn at most two a pixel column.

/**
 * Round tick positions covering [lo, hi].
 * @param {number} lo
 * @param {number} hi
 * @param {number} count  about how many
 * @returns {number[]}
 */
export function ticks(lo, hi, count = 4) {
  const span = hi - lo;
  if (!(span > 0)) return [lo];
  const raw = span / count;
  const mag = 10 ** Math.floor(Math.log10(raw));
  const step = [1, 2, 2.5, 5, 10].map((f) => f * mag).find((s) => s >= raw) ?? raw;
  const out = [];
  for (let v = Math.ceil(lo / step) * step; v <= hi + step * 1e-9; v += step) {
    out.push(Math.abs(v) < step * 1e-9 ? 0 : v);
  }
  return out;
}

function label(v) {
  const a = Math.abs(v);
  if (a === 0) return "0";
  if (a >= 1000 || a < 0.01) return v.toExponential(0);
  return String(Number(v.toPrecision(3)));
}

/** A live plot of a few series against trial time. */
export class StripChart {
  /**
   * @param {HTMLCanvasElement} canvas
   * @param {{title: string, unit: string, series: {label: string, colour: string,
   *          dash?: number[]}[], minDt?: number, zeroLine?: boolean}} spec
   */
  constructor(canvas, spec) {
    this.canvas = canvas;
    this.spec = spec;
    this.minDt = spec.minDt ?? 0.1;
    this.clear();
  }

  /** Forget every point. */
  clear() {
    this.t = [];
    this.values = this.spec.series.map(() => []);
    this.dirty = true;
  }

  /**
   * Add one sample.
   * @param {number} t  trial time (s)
   * @param {number[]} values  one per series
   */
  push(t, values) {
    const last = this.t.length ? this.t[this.t.length - 1] : -Infinity;
    if (t < last) this.clear();
    else if (t - last < this.minDt) return;
    this.t.push(t);
    values.forEach((v, i) => this.values[i].push(v));
    this.dirty = true;
  }

  /** Redraw if anything changed (call from requestAnimationFrame). */
  draw() {
    const c = this.canvas;
    const box = c.getBoundingClientRect();
    const dpr = window.devicePixelRatio || 1;
    const w = Math.max(1, Math.floor(box.width));
    const h = Math.max(1, Math.floor(box.height));
    if (c.width !== Math.round(w * dpr) || c.height !== Math.round(h * dpr)) {
      c.width = Math.round(w * dpr);
      c.height = Math.round(h * dpr);
      this.dirty = true;
    }
    if (!this.dirty) return;
    this.dirty = false;
    const ctx = c.getContext("2d");
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.clearRect(0, 0, w, h);
    const pad = { l: 44, r: 10, t: 18, b: 20 };
    const pw = w - pad.l - pad.r;
    const ph = h - pad.t - pad.b;
    ctx.font = "11px system-ui, sans-serif";
    ctx.fillStyle = "#1b2430";
    ctx.textBaseline = "top";
    ctx.textAlign = "left";
    ctx.fillText(`${this.spec.title} [${this.spec.unit}]`, 4, 2);
    // legend, right-aligned on the title line
    let x = w - pad.r;
    ctx.textAlign = "right";
    for (const s of [...this.spec.series].reverse()) {
      ctx.fillStyle = "#4a5562";
      ctx.fillText(s.label, x, 3);
      x -= ctx.measureText(s.label).width + 4;
      ctx.strokeStyle = s.colour;
      ctx.lineWidth = 2;
      ctx.setLineDash(s.dash ?? []);
      ctx.beginPath();
      ctx.moveTo(x - 14, 9);
      ctx.lineTo(x, 9);
      ctx.stroke();
      ctx.setLineDash([]);
      x -= 22;
    }
    const n = this.t.length;
    const tmax = Math.max(10, n ? this.t[n - 1] : 0);
    let lo = Infinity;
    let hi = -Infinity;
    for (const vs of this.values) {
      for (const v of vs) {
        if (Number.isFinite(v)) {
          lo = Math.min(lo, v);
          hi = Math.max(hi, v);
        }
      }
    }
    if (!Number.isFinite(lo)) {
      lo = 0;
      hi = 1;
    }
    if (this.spec.zeroLine) {
      lo = Math.min(lo, 0);
      hi = Math.max(hi, 0);
    }
    if (hi - lo < 1e-9) {
      hi += 0.5 * (Math.abs(hi) || 1);
      lo -= 0.5 * (Math.abs(lo) || 1);
    }
    const m = 0.06 * (hi - lo);
    lo -= m;
    hi += m;
    const X = (t) => pad.l + (t / tmax) * pw;
    const Y = (v) => pad.t + ((hi - v) / (hi - lo)) * ph;
    // axes and ticks
    ctx.strokeStyle = "#d5d9de";
    ctx.lineWidth = 1;
    ctx.fillStyle = "#4a5562";
    ctx.textAlign = "right";
    ctx.textBaseline = "middle";
    for (const v of ticks(lo, hi, 3)) {
      const y = Math.round(Y(v)) + 0.5;
      ctx.beginPath();
      ctx.moveTo(pad.l, y);
      ctx.lineTo(pad.l + pw, y);
      ctx.stroke();
      ctx.fillText(label(v), pad.l - 4, y);
    }
    ctx.textAlign = "center";
    ctx.textBaseline = "top";
    for (const t of ticks(0, tmax, 5)) {
      ctx.fillText(label(t), X(t), pad.t + ph + 4);
    }
    ctx.textAlign = "left";
    ctx.fillText("t [s]", 4, pad.t + ph + 4);
    ctx.strokeStyle = "#8a939e";
    ctx.beginPath();
    ctx.moveTo(pad.l + 0.5, pad.t);
    ctx.lineTo(pad.l + 0.5, pad.t + ph);
    ctx.lineTo(pad.l + pw, pad.t + ph + 0.5);
    ctx.stroke();
    // series, thinned to two points a pixel column
    const stride = Math.max(1, Math.floor(n / (2 * pw)));
    this.spec.series.forEach((s, i) => {
      const vs = this.values[i];
      ctx.strokeStyle = s.colour;
      ctx.lineWidth = 1.5;
      ctx.setLineDash(s.dash ?? []);
      ctx.beginPath();
      let started = false;
      for (let k = 0; k < n; k += stride) {
        const v = vs[k];
        if (!Number.isFinite(v)) continue;
        if (started) ctx.lineTo(X(this.t[k]), Y(v));
        else ctx.moveTo(X(this.t[k]), Y(v));
        started = true;
      }
      if (n && Number.isFinite(vs[n - 1])) ctx.lineTo(X(this.t[n - 1]), Y(vs[n - 1]));
      ctx.stroke();
      ctx.setLineDash([]);
    });
  }
}
