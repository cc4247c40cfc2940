// The participant page: the field, z and q_r, and nothing the participant should not see
// (the scenario's [display] may turn on more). One app object; drawing on
// requestAnimationFrame from the newest frame, never inside the socket handler.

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

/** The participant page's one app object. */
class ParticipantApp {
  constructor() {
    const params = new URLSearchParams(window.location.search);
    this.trial = params.get("trial");
    this.token = params.get("token");
    this.stage = document.getElementById("stage");
    this.overlay = document.getElementById("overlay");
    this.overlayTitle = document.getElementById("overlay-title");
    this.overlayText = document.getElementById("overlay-text");
    this.live = document.getElementById("live");
    this.view = new FieldView(
      document.getElementById("static-layer"),
      document.getElementById("dynamic-layer"),
    );
    this.hello = null;
    this.frame = null; // the newest frame
    this.state = null; // the trial's state
    this.reason = null;
    this.connected = false;
    this.trail = new Trail(TRAIL_SECONDS);
    this.command = { vx: 0, vy: 0, arrow: null };
    this.dirty = true;
    this.stats = { frames: 0, painted: 0, latency: [] }; // frame-to-paint, ms
    this.input = new OperatorInput(this.stage, this.view, (c) => this.onInput(c));
    this.socket = null;
    this.commands = null;
  }

  start() {
    if (!this.trial || !this.token) {
      this.show("This page opens from a trial link", "Ask the experimenter for your link.");
      return;
    }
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
    window.addEventListener("resize", () => {
      this.view.resize();
      this.dirty = true;
    });
    window.addEventListener("error", (e) => this.show("Something went wrong", String(e.message)));
    window.addEventListener("pagehide", () => {
      this.commands.set(0, 0);
      this.socket.close();
    });
    requestAnimationFrame((t) => this.paint(t));
  }

  onHello(m) {
    this.hello = m;
    const show = m.display;
    this.view.setScene({
      field: m.field,
      obstacles: show.obstacles ? m.obstacles : null,
      reference: show.reference ? m.reference : null,
    });
    const label = document.getElementById("condition");
    label.hidden = !(show.condition && m.condition);
    label.textContent = show.condition && m.condition ? `Condition: ${m.condition}` : "";
    this.input.configure(m.drag_gain, m.vmax);
    this.commands.configure(m.command_rate, m.deadman);
    this.trail.reset(show.trail && m.trail ? m.trail : [], m.t);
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
  }

  onError(m) {
    if (m.code === "rate-limit") return; // the pacing already keeps under it; nothing to do
    if (m.code === "busy") return; // the socket retries at once
    this.show("Cannot join this trial", m.message);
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
  }

  onInput(c) {
    this.command = c;
    if (this.commands) this.commands.set(c.vx, c.vy);
    this.dirty = true;
  }

  /** The overlay for the trial's state. */
  overlayFor(previous) {
    switch (this.state) {
      case "created":
        this.show("Waiting for the experimenter", "The trial starts soon.");
        break;
      case "running":
        if (previous !== "running") this.flash("Running", "Press and drag to move the blue dot.");
        break;
      case "paused":
        this.show("Paused", PAUSE_REASONS[this.reason] ?? `Paused (${this.reason}).`);
        break;
      case "finished":
        this.show("Finished", "Thank you. You may close this page.");
        break;
      case "interrupted":
        this.show("Interrupted", "The trial was interrupted. Please tell the experimenter.");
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

  /** A message that fades by itself (it never blocks the input). */
  flash(title, text) {
    this.show(title, text);
    this.overlay.classList.add("brief");
    this.flashTimer = setTimeout(() => {
      this.overlay.hidden = true;
    }, 2500);
  }

  paint(now) {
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

const app = new ParticipantApp();
window.hrnParticipant = app; // the one app object (tests and the console read its stats)
app.start();
