// One trial on the participant page: the field, z and q_r (moving with the frames' `qr` when
// the scenario's reference moves), and nothing the participant should not see (the
// scenario's [display] may turn on more). Mounted by the plain trial link (participant.js)
// and by each trial step of a session (session.js); drawing on requestAnimationFrame from
// the newest frame, never inside the socket handler.

import { FieldView, Trail } from "./field.js";
import { OperatorInput } from "./input.js";
import { CommandStream, TrialSocket, socketUrl } from "./protocol.js";

/** Seconds of z's trail shown. */
const TRAIL_SECONDS = 8;

const PAUSE_REASONS = {
  pause: "The experimenter paused the trial.",
  estop: "Emergency stop: the robots are halted.",
  disconnect: "The connection was lost.",
};

/** What the status card says in each trial state, for a plain trial link. */
export const TRIAL_TEXTS = {
  created: ["Waiting for the experimenter", "The trial starts soon."],
  finished: ["Finished", "Thank you. You may close this page."],
  interrupted: ["Interrupted", "The trial was interrupted. Please tell the experimenter."],
};

/** The elements of the page a trial view draws in (all inside `stage`). */
export function stageElements(doc = document) {
  const $ = (id) => {
    const el = doc.getElementById(id);
    if (!el) throw new Error(`the page has no element #${id}`);
    return el;
  };
  return {
    stage: $("stage"),
    staticLayer: $("static-layer"),
    dynamicLayer: $("dynamic-layer"),
    condition: $("condition"),
    overlay: $("overlay"),
    overlayTitle: $("overlay-title"),
    overlayText: $("overlay-text"),
    live: $("live"),
  };
}

/** One trial's live view and input; `start()` joins it, `stop()` leaves it. */
export class TrialView {
  /**
   * @param {ReturnType<typeof stageElements>} el
   * @param {{trial: string|null, token: string|null,
   *          texts?: Record<string, [string, string]|null>,
   *          onChange?: (view: TrialView) => void}} options
   *   `texts` replaces TRIAL_TEXTS per state (null: no card in that state); `onChange` is
   *   called after every change of state or connection.
   */
  constructor(el, { trial, token, texts = {}, onChange = () => {} }) {
    this.el = el;
    this.trial = trial;
    this.token = token;
    this.texts = { ...TRIAL_TEXTS, ...texts };
    this.onChange = onChange;
    this.stage = el.stage;
    this.overlay = el.overlay;
    this.overlayTitle = el.overlayTitle;
    this.overlayText = el.overlayText;
    this.live = el.live;
    this.view = new FieldView(el.staticLayer, el.dynamicLayer);
    this.hello = null;
    this.frame = null; // the newest frame
    this.state = null; // the trial's state
    this.reason = null;
    this.connected = false;
    this.refused = null; // why the server refused this link, if it did
    this.trail = new Trail(TRAIL_SECONDS);
    this.command = { vx: 0, vy: 0, arrow: null };
    this.dirty = true;
    this.stats = { frames: 0, painted: 0, latency: [] }; // frame-to-paint, ms
    this.input = new OperatorInput(this.stage, this.view, (c) => this.onInput(c));
    this.socket = null;
    this.commands = null;
    this.running = false;
    this.listeners = [
      ["resize", () => {
        this.view.resize();
        this.dirty = true;
      }],
      ["error", (e) => this.show("Something went wrong", String(e.message))],
      ["pagehide", () => this.release()],
    ];
  }

  start() {
    if (!this.trial || !this.token) {
      this.show("This page opens from a trial link", "Ask the experimenter for your link.");
      return;
    }
    this.running = true;
    this.stage.hidden = false;
    this.view.resize();
    this.el.condition.hidden = true;
    this.show("Connecting…", "");
    this.socket = new TrialSocket(socketUrl(this.trial, "participant", this.token), {
      hello: (m) => this.onHello(m),
      frame: (m) => this.onFrame(m),
      status: (m) => this.onStatus(m.state, m.reason),
      error: (m) => this.onError(m),
      connection: (c) => this.onConnection(c),
    });
    this.commands = new CommandStream(this.socket);
    this.socket.connect();
    for (const [name, fn] of this.listeners) window.addEventListener(name, fn);
    requestAnimationFrame((t) => this.paint(t));
  }

  /** Leave the trial: zero the command, close the socket, stop drawing and listening. */
  stop() {
    this.release();
    this.running = false;
    this.input.setEnabled(false);
    for (const [name, fn] of this.listeners) window.removeEventListener(name, fn);
    clearTimeout(this.flashTimer);
    const qr = this.frame?.qr ?? null; // q_r stays where it was last
    this.view.drawDynamic({ z: null, qr, trail: [], arrow: null, robots: null, edges: null });
  }

  release() {
    if (this.commands) this.commands.set(0, 0);
    if (this.socket) this.socket.close();
  }

  onHello(m) {
    this.hello = m;
    const show = m.display;
    this.view.setScene({
      field: m.field,
      obstacles: show.obstacles ? m.obstacles : null,
      reference: show.reference ? m.reference : null,
    });
    const label = this.el.condition;
    label.hidden = !(show.condition && m.condition);
    label.textContent = show.condition && m.condition ? `Condition: ${m.condition}` : "";
    this.input.configure(m.drag_gain, m.vmax);
    this.commands.configure(m.command_rate, m.deadman);
    this.trail.reset(show.trail && m.trail ? m.trail : [], m.t);
    this.refused = null;
    this.onStatus(m.state, null);
    this.dirty = true;
  }

  onFrame(m) {
    this.frame = m;
    this.stats.frames += 1;
    if (m.z && this.hello?.display.trail) this.trail.push(m.t, m.z);
    this.dirty = true;
  }

  onStatus(state, reason) {
    const was = this.state;
    this.state = state;
    if (reason) this.reason = reason;
    this.input.setEnabled(state === "running" && this.connected);
    this.overlayFor(was);
    this.onChange(this);
  }

  onError(m) {
    if (m.code === "rate-limit") return; // the pacing already keeps under it; nothing to do
    if (m.code === "busy") return; // the socket retries at once
    this.refused = m.message;
    this.show("Cannot join this trial", m.message);
    this.onChange(this);
  }

  onConnection(c) {
    this.connected = c.open;
    if (c.open) return; // hello follows, and sets the overlay
    this.input.setEnabled(false);
    if (c.final) {
      if (this.state === "finished" || this.state === "interrupted") this.overlayFor(null);
      else if (!this.overlay.hidden && this.overlayTitle.textContent === "Cannot join this trial") {
        // keep the server's reason on screen
      } else this.show("Disconnected", c.reason || "The trial is no longer available.");
    } else {
      this.show("Reconnecting…", "The connection was lost; trying again.");
    }
    this.onChange(this);
  }

  onInput(c) {
    if (!this.running) return; // a view that was stopped (its input keeps its listeners)
    this.command = c;
    if (this.commands) this.commands.set(c.vx, c.vy);
    this.dirty = true;
  }

  /** The overlay for the trial's state. */
  overlayFor(previous) {
    const said = this.texts[this.state];
    switch (this.state) {
      case "created":
      case "finished":
      case "interrupted":
        if (said) this.show(said[0], said[1]);
        else this.hide();
        break;
      case "running":
        if (previous !== "running") this.flash("Running", "Press and drag to move the blue dot.");
        break;
      case "paused":
        this.show("Paused", PAUSE_REASONS[this.reason] ?? `Paused (${this.reason}).`);
        break;
      default:
        throw new Error(`unknown trial state ${JSON.stringify(this.state)}`);
    }
  }

  show(title, text) {
    clearTimeout(this.flashTimer);
    this.overlay.hidden = false;
    this.overlay.classList.remove("brief");
    this.overlay.dataset.state = this.state ?? "";
    this.overlayTitle.textContent = title;
    this.overlayText.textContent = text;
    this.live.textContent = `${title}. ${text}`;
  }

  hide() {
    clearTimeout(this.flashTimer);
    this.overlay.hidden = true;
  }

  /** A message that fades by itself (it never blocks the input). */
  flash(title, text) {
    this.show(title, text);
    this.overlay.classList.add("brief");
    this.flashTimer = setTimeout(() => {
      this.overlay.hidden = true;
    }, 2500);
  }

  paint(now) {
    if (!this.running) return;
    requestAnimationFrame((t) => this.paint(t));
    if (!this.dirty || !this.hello) return;
    this.dirty = false;
    const f = this.frame;
    const show = this.hello.display;
    const robots =
      show.robots && f?.eta && this.hello.robots
        ? { eta: f.eta, q: f.q, radius: this.hello.robots.radius, accessible: this.hello.robots.accessible }
        : null;
    this.view.drawDynamic({
      z: show.z && f ? f.z : null,
      qr: f?.qr ?? null, // present only when q_r moves: q_r now, never delayed
      trail: this.trail.points,
      arrow: this.command.arrow,
      robots,
      edges: show.graph ? this.hello.graph : null,
    });
    if (f) {
      this.stats.painted += 1;
      const paintedAt = performance.timeOrigin + now; // ms since the epoch
      const lat = this.stats.latency;
      lat.push(paintedAt - f.ts * 1000);
      if (lat.length > 600) lat.shift();
    }
  }
}
