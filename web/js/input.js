// Wires the participant's input: press and drag anywhere (mouse, pen or touch, through
// pointer events), or the arrow keys. The command is u_h = gain * (pointer - press point),
// in m/s with the drag measured in metres of the field (y up), its length capped at the
// operator speed limit. Releasing, leaving the window, losing focus or hiding the page
// makes it zero.

/** Arrow keys' share of the speed limit; with Shift, the full limit. */
export const KEY_SPEED = 0.5;

const KEYS = {
  ArrowLeft: [-1, 0],
  ArrowRight: [1, 0],
  ArrowUp: [0, 1],
  ArrowDown: [0, -1],
};

/**
 * Cap a vector's length at vmax, keeping its direction.
 * @param {number} vx
 * @param {number} vy
 * @param {number} vmax
 * @returns {number[]}
 */
export function saturate(vx, vy, vmax) {
  const s = Math.hypot(vx, vy);
  return s > vmax && s > 0 ? [(vx * vmax) / s, (vy * vmax) / s] : [vx, vy];
}

/**
 * The participant's velocity command from a drag or the arrow keys.
 *
 * `onChange({vx, vy, arrow})` is called on every change: the command (m/s) and the arrow
 * to draw from z (metres: the command divided by the gain, or null when released).
 */
export class OperatorInput {
  /**
   * @param {HTMLElement} surface  the element to press on (the whole window's canvas)
   * @param {import("./field.js").FieldView} view  for pixels -> metres
   * @param {(command: {vx: number, vy: number, arrow: number[]|null}) => void} onChange
   */
  constructor(surface, view, onChange) {
    this.surface = surface;
    this.view = view;
    this.onChange = onChange;
    this.gain = 1;
    this.vmax = 0.2;
    this.enabled = false;
    this.pointer = null; // {id, x0, y0}
    this.keys = new Set();
    this.shift = false;
    this.vx = 0;
    this.vy = 0;
    this.wire();
  }

  /**
   * The server's gain (1/s) and speed limit (m/s), from `hello`.
   * @param {number} gain
   * @param {number} vmax
   */
  configure(gain, vmax) {
    this.gain = gain;
    this.vmax = vmax;
  }

  /** Accept input (a running trial) or not (anything else: the command is zero). */
  setEnabled(on) {
    this.enabled = on;
    if (!on) this.release();
  }

  wire() {
    const s = this.surface;
    s.addEventListener("pointerdown", (e) => this.down(e));
    s.addEventListener("pointermove", (e) => this.move(e));
    for (const type of ["pointerup", "pointercancel", "pointerleave"]) {
      s.addEventListener(type, (e) => {
        if (this.pointer && e.pointerId === this.pointer.id) this.release();
      });
    }
    s.addEventListener("contextmenu", (e) => e.preventDefault());
    window.addEventListener("keydown", (e) => this.key(e, true));
    window.addEventListener("keyup", (e) => this.key(e, false));
    window.addEventListener("blur", () => this.release());
    document.addEventListener("visibilitychange", () => {
      if (document.hidden) this.release();
    });
  }

  down(e) {
    if (!e.isPrimary || (e.pointerType === "mouse" && e.button !== 0)) return;
    e.preventDefault();
    this.surface.focus({ preventScroll: true });
    if (!this.enabled) return;
    this.pointer = { id: e.pointerId, x0: e.clientX, y0: e.clientY };
    this.update(0, 0);
  }

  move(e) {
    if (!this.pointer || e.pointerId !== this.pointer.id) return;
    const [mx, my] = this.view.pixelsToMetres(e.clientX - this.pointer.x0, e.clientY - this.pointer.y0);
    this.update(mx, my);
  }

  key(e, pressed) {
    if (!(e.key in KEYS)) {
      if (e.key === "Shift") {
        this.shift = pressed;
        if (this.keys.size) this.keyCommand();
      }
      return;
    }
    e.preventDefault();
    if (pressed) this.keys.add(e.key);
    else this.keys.delete(e.key);
    this.shift = e.shiftKey;
    if (!this.enabled) return;
    if (this.pointer) return; // a drag in progress wins
    this.keyCommand();
  }

  keyCommand() {
    let dx = 0;
    let dy = 0;
    for (const k of this.keys) {
      dx += KEYS[k][0];
      dy += KEYS[k][1];
    }
    const len = Math.hypot(dx, dy);
    if (len === 0) {
      this.emit(0, 0, null);
      return;
    }
    const speed = this.vmax * (this.shift ? 1 : KEY_SPEED);
    const vx = (dx / len) * speed;
    const vy = (dy / len) * speed;
    this.emit(vx, vy, [vx / this.gain, vy / this.gain]);
  }

  /** A drag of (mx, my) metres from the press point. */
  update(mx, my) {
    const [vx, vy] = saturate(this.gain * mx, this.gain * my, this.vmax);
    this.emit(vx, vy, [vx / this.gain, vy / this.gain]);
  }

  /** Zero: released, left the window, lost focus, or input turned off. */
  release() {
    this.pointer = null;
    this.keys.clear();
    this.emit(0, 0, null);
  }

  emit(vx, vy, arrow) {
    this.vx = vx;
    this.vy = vy;
    this.onChange({ vx, vy, arrow });
  }
}
