// Renders the field: metres to pixels (y up, as in the paper's figures), the static
// geometry (field, obstacles) on its own canvas layer, and what moves (q_r with its
// tolerance ring, the trail, z, the command arrow, robots) on a second layer redrawn from the
// newest frame. q_r is on the moving layer because a `[reference] motion` moves it: the
// static layer is redrawn only on resize.

/** Colours shared with the figures (server/figures/canvas.py). */
export const COLOURS = Object.freeze({
  z: "#1f4fd1",
  reference: "#d62728",
  obstacle: "#9aa0a6",
  field: "#ffffff",
  outside: "#eef0f3",
  border: "#b8bec6",
  robot: "#5f6b7a",
  accessible: "#c3c8cf",
  edge: "#9fb3c8",
  arrow: "#1f4fd1",
  broken: "#d62728",
});

/**
 * A field drawn on two stacked canvases that fill their container.
 *
 * Coordinates: metres in the field [0, width] x [0, height] with y up; pixels are CSS
 * pixels from the canvas' top-left corner. The field keeps its aspect ratio and is centred
 * with `margin` CSS pixels around it.
 */
export class FieldView {
  /**
   * @param {HTMLCanvasElement} staticCanvas  the layer for geometry that never moves
   * @param {HTMLCanvasElement} dynamicCanvas the layer redrawn every animation frame
   * @param {{margin?: number}} [options]
   */
  constructor(staticCanvas, dynamicCanvas, options = {}) {
    this.staticCanvas = staticCanvas;
    this.dynamicCanvas = dynamicCanvas;
    this.margin = options.margin ?? 24;
    this.scene = null;
    this.scale = 1; // CSS px per metre
    this.x0 = 0; // CSS px of x = 0
    this.y0 = 0; // CSS px of y = 0 (the field's bottom edge)
    this.cssWidth = 0;
    this.cssHeight = 0;
    this.referenceAt = null; // CSS px where q_r was last drawn
  }

  /**
   * Set what the field holds (from a `hello` message) and redraw the static layer.
   * `reference` is q_r when it does not move (or where it was at join): `drawDynamic`
   * draws it there unless its state gives a newer one.
   * @param {{field: {width: number, height: number}, obstacles?: object[]|null,
   *          reference?: number[]|null, tolerance?: number|null, showTolerance?: boolean}} scene
   */
  setScene(scene) {
    this.scene = scene;
    this.resize();
  }

  /** Fit the canvases to their container (and the device's pixel ratio); redraw static. */
  resize() {
    const box = this.dynamicCanvas.parentElement.getBoundingClientRect();
    const dpr = window.devicePixelRatio || 1;
    this.cssWidth = Math.max(1, Math.floor(box.width));
    this.cssHeight = Math.max(1, Math.floor(box.height));
    for (const c of [this.staticCanvas, this.dynamicCanvas]) {
      c.width = Math.round(this.cssWidth * dpr);
      c.height = Math.round(this.cssHeight * dpr);
      c.style.width = `${this.cssWidth}px`;
      c.style.height = `${this.cssHeight}px`;
      c.getContext("2d").setTransform(dpr, 0, 0, dpr, 0, 0);
    }
    if (!this.scene) return;
    const { width, height } = this.scene.field;
    const m = this.margin;
    this.scale = Math.max(
      1e-6,
      Math.min((this.cssWidth - 2 * m) / width, (this.cssHeight - 2 * m) / height),
    );
    this.x0 = (this.cssWidth - width * this.scale) / 2;
    this.y0 = (this.cssHeight + height * this.scale) / 2;
    this.drawStatic();
  }

  /**
   * Metres to CSS pixels.
   * @param {number[]} p  [x, y] in metres
   * @returns {number[]} [px, py]
   */
  toPixel(p) {
    return [this.x0 + p[0] * this.scale, this.y0 - p[1] * this.scale];
  }

  /**
   * A displacement in CSS pixels as one in metres (y flipped).
   * @param {number} dx
   * @param {number} dy
   * @returns {number[]} [mx, my]
   */
  pixelsToMetres(dx, dy) {
    return [dx / this.scale, -dy / this.scale];
  }

  /** Draw the static layer: the field and its obstacles. */
  drawStatic() {
    const ctx = this.staticCanvas.getContext("2d");
    const { width, height } = this.scene.field;
    ctx.clearRect(0, 0, this.cssWidth, this.cssHeight);
    ctx.fillStyle = COLOURS.outside;
    ctx.fillRect(0, 0, this.cssWidth, this.cssHeight);
    const [fx, fy] = this.toPixel([0, height]);
    ctx.fillStyle = COLOURS.field;
    ctx.fillRect(fx, fy, width * this.scale, height * this.scale);
    ctx.strokeStyle = COLOURS.border;
    ctx.lineWidth = 1;
    ctx.strokeRect(fx + 0.5, fy + 0.5, width * this.scale - 1, height * this.scale - 1);
    for (const ob of this.scene.obstacles ?? []) this.drawObstacle(ctx, ob);
  }

  /**
   * q_r as the red dot, with its tolerance ring when the scene shows it (`drawDynamic` keeps
   * where it drew it last, in CSS px, as `referenceAt`: null when it drew none).
   * @param {CanvasRenderingContext2D} ctx
   * @param {number[]} ref  [x, y] in metres
   */
  drawReference(ctx, ref) {
    if (this.scene.showTolerance && this.scene.tolerance) {
      this.disc(ctx, ref, this.scene.tolerance * this.scale, null, "rgba(214,39,40,0.35)");
    }
    this.disc(ctx, ref, 8, COLOURS.reference);
  }

  /**
   * One obstacle of the scenario (box, circle, segment, polygon), in field coordinates.
   * @param {CanvasRenderingContext2D} ctx
   * @param {object} ob
   */
  drawObstacle(ctx, ob) {
    ctx.fillStyle = COLOURS.obstacle;
    ctx.beginPath();
    switch (ob.kind) {
      case "box": {
        const [x0, y0] = this.toPixel([ob.min[0], ob.max[1]]);
        const [x1, y1] = this.toPixel([ob.max[0], ob.min[1]]);
        ctx.rect(x0, y0, x1 - x0, y1 - y0);
        break;
      }
      case "circle": {
        const [cx, cy] = this.toPixel(ob.center);
        ctx.arc(cx, cy, ob.radius * this.scale, 0, 2 * Math.PI);
        break;
      }
      case "polygon":
        ob.points.forEach((p, i) => {
          const [px, py] = this.toPixel(p);
          if (i === 0) ctx.moveTo(px, py);
          else ctx.lineTo(px, py);
        });
        ctx.closePath();
        break;
      case "segment": {
        const [ax, ay] = ob.a;
        const [bx, by] = ob.b;
        const len = Math.hypot(bx - ax, by - ay) || 1;
        const h = (ob.thickness ?? 0.02) / 2;
        const nx = (-(by - ay) / len) * h;
        const ny = ((bx - ax) / len) * h;
        [
          [ax + nx, ay + ny],
          [bx + nx, by + ny],
          [bx - nx, by - ny],
          [ax - nx, ay - ny],
        ].forEach((p, i) => {
          const [px, py] = this.toPixel(p);
          if (i === 0) ctx.moveTo(px, py);
          else ctx.lineTo(px, py);
        });
        ctx.closePath();
        break;
      }
      default:
        throw new Error(`obstacle: unknown kind ${JSON.stringify(ob.kind)}`);
    }
    ctx.fill();
  }

  /**
   * A filled (and/or stroked) disc of a radius in CSS pixels at a point in metres.
   * @param {CanvasRenderingContext2D} ctx
   * @param {number[]} p
   * @param {number} r
   * @param {string|null} fill
   * @param {string|null} [stroke]
   */
  disc(ctx, p, r, fill, stroke = null) {
    const [px, py] = this.toPixel(p);
    ctx.beginPath();
    ctx.arc(px, py, r, 0, 2 * Math.PI);
    if (fill) {
      ctx.fillStyle = fill;
      ctx.fill();
    }
    if (stroke) {
      ctx.strokeStyle = stroke;
      ctx.lineWidth = 1.5;
      ctx.stroke();
    }
  }

  /**
   * Redraw the moving layer.
   * @param {{z?: number[]|null, qr?: number[]|null, trail?: number[][], arrow?: number[]|null,
   *          robots?: {eta: number[][], q?: number[][]|null, radius: number,
   *                    accessible: number[]}|null, edges?: number[][]|null}} state
   *   qr: q_r now (a frame's `qr`), else the scene's `reference`; arrow: a displacement in
   *   metres drawn from z; robot ids in `accessible` are 1-based.
   */
  drawDynamic(state) {
    const ctx = this.dynamicCanvas.getContext("2d");
    ctx.clearRect(0, 0, this.cssWidth, this.cssHeight);
    this.referenceAt = null;
    if (!this.scene) return;
    const ref = this.scene.reference ? (state.qr ?? this.scene.reference) : null;
    if (ref) {
      this.drawReference(ctx, ref);
      this.referenceAt = this.toPixel(ref);
    }
    if (state.robots) this.drawRobots(ctx, state.robots, state.edges);
    const trail = state.trail ?? [];
    if (trail.length > 1) {
      ctx.lineWidth = 2;
      ctx.lineCap = "round";
      ctx.lineJoin = "round";
      const n = trail.length;
      for (let i = 1; i < n; i++) {
        const [ax, ay] = this.toPixel(trail[i - 1]);
        const [bx, by] = this.toPixel(trail[i]);
        ctx.strokeStyle = `rgba(31,79,209,${(0.05 + 0.45 * (i / n)).toFixed(3)})`;
        ctx.beginPath();
        ctx.moveTo(ax, ay);
        ctx.lineTo(bx, by);
        ctx.stroke();
      }
    }
    if (state.z) {
      this.disc(ctx, state.z, 7, COLOURS.z);
      if (state.arrow && Math.hypot(state.arrow[0], state.arrow[1]) > 1e-9) {
        this.drawArrow(ctx, state.z, state.arrow);
      }
    }
  }

  /**
   * Every robot: its body (eta) as a disc of its radius, accessible ones filled grey as in
   * the paper's field figure, q_i as a small dot, and the graph's edges between bodies.
   */
  drawRobots(ctx, robots, edges) {
    const { eta, q, radius, accessible } = robots;
    const acc = new Set(accessible);
    if (edges) {
      ctx.strokeStyle = COLOURS.edge;
      ctx.lineWidth = 1;
      ctx.beginPath();
      for (const [i, j] of edges) {
        const [ax, ay] = this.toPixel(eta[i - 1]);
        const [bx, by] = this.toPixel(eta[j - 1]);
        ctx.moveTo(ax, ay);
        ctx.lineTo(bx, by);
      }
      ctx.stroke();
      // Edges whose link broke passivity (the console's links panel): thick and red.
      if (robots.broken?.some(Boolean)) {
        ctx.strokeStyle = COLOURS.broken;
        ctx.lineWidth = 3;
        ctx.beginPath();
        edges.forEach(([i, j], h) => {
          if (!robots.broken[h]) return;
          const [ax, ay] = this.toPixel(eta[i - 1]);
          const [bx, by] = this.toPixel(eta[j - 1]);
          ctx.moveTo(ax, ay);
          ctx.lineTo(bx, by);
        });
        ctx.stroke();
      }
    }
    const r = Math.max(3, radius * this.scale);
    ctx.font = `${Math.max(9, Math.min(13, r))}px system-ui, sans-serif`;
    ctx.textAlign = "center";
    ctx.textBaseline = "middle";
    eta.forEach((p, k) => {
      const id = k + 1;
      this.disc(ctx, p, r, acc.has(id) ? COLOURS.accessible : COLOURS.field, COLOURS.robot);
      const [px, py] = this.toPixel(p);
      ctx.fillStyle = "#1b2430";
      ctx.fillText(String(id), px, py);
    });
    if (q) for (const p of q) this.disc(ctx, p, 2.5, COLOURS.robot);
  }

  /** An arrow from point p (metres) along the displacement d (metres). */
  drawArrow(ctx, p, d) {
    const [ax, ay] = this.toPixel(p);
    const [bx, by] = this.toPixel([p[0] + d[0], p[1] + d[1]]);
    const ang = Math.atan2(by - ay, bx - ax);
    const len = Math.hypot(bx - ax, by - ay);
    const head = Math.min(12, 0.5 * len + 4);
    ctx.strokeStyle = COLOURS.arrow;
    ctx.fillStyle = COLOURS.arrow;
    ctx.lineWidth = 2.5;
    ctx.beginPath();
    ctx.moveTo(ax, ay);
    ctx.lineTo(bx - head * 0.6 * Math.cos(ang), by - head * 0.6 * Math.sin(ang));
    ctx.stroke();
    ctx.beginPath();
    ctx.moveTo(bx, by);
    ctx.lineTo(bx - head * Math.cos(ang - 0.4), by - head * Math.sin(ang - 0.4));
    ctx.lineTo(bx - head * Math.cos(ang + 0.4), by - head * Math.sin(ang + 0.4));
    ctx.closePath();
    ctx.fill();
  }
}

/**
 * A short trail: the newest points of z no older than `seconds` of trial time.
 */
export class Trail {
  /** @param {number} seconds */
  constructor(seconds) {
    this.seconds = seconds;
    this.points = []; // [x, y]
    this.times = [];
  }

  /**
   * Start again from a trail the server sent (points evenly spaced up to time t).
   * @param {number[][]} points
   * @param {number} t  trial time of the last point (s)
   * @param {number} spacing  seconds between points, assumed when unknown
   */
  reset(points, t, spacing = 0.05) {
    const n = points.length;
    this.points = [];
    this.times = [];
    points.forEach((p, i) => this.push(t - (n - 1 - i) * spacing, p));
  }

  /** Add z at trial time t; forget points older than `seconds`. */
  push(t, p) {
    const last = this.times.length ? this.times[this.times.length - 1] : -Infinity;
    if (t < last - 1) {
      // time went back (another trial): start again
      this.points = [];
      this.times = [];
    } else if (t - last < 1 / 30) {
      return; // at most 30 points a second: a smooth line, a small canvas path
    }
    this.points.push([p[0], p[1]]);
    this.times.push(t);
    let drop = 0;
    while (drop < this.times.length && this.times[drop] < t - this.seconds) drop++;
    if (drop) {
      this.points.splice(0, drop);
      this.times.splice(0, drop);
    }
  }
}
