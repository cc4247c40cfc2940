// Speaks the trial websocket of server/protocol.py (v = 1): JSON objects tagged by `type`.
// Server -> browser: hello, frame, status, error, pong. Browser -> server: command, ping.
// Messages are dispatched on `type`; an unknown type or version throws.

/** The protocol version this client speaks. */
export const VERSION = 1;

/** Seconds of silence after which the server counts a participant as gone, until `hello`
 * says otherwise (server/protocol.py HEARTBEAT). */
const DEFAULT_HEARTBEAT = 1.0;
/** A ping goes out when nothing was sent for this fraction of the heartbeat. */
const IDLE_FRACTION = 0.25;

/** Error codes after which reconnecting cannot help. */
const FINAL_ERRORS = new Set(["forbidden", "not-found", "model-driven", "version"]);

/**
 * The websocket URL of a trial for a role and token, on this page's server.
 * @param {string} trial
 * @param {"participant"|"observer"|"experimenter"} role
 * @param {string} token
 * @returns {string}
 */
export function socketUrl(trial, role, token) {
  const scheme = window.location.protocol === "https:" ? "wss:" : "ws:";
  const q = new URLSearchParams({ role, token });
  return `${scheme}//${window.location.host}/ws/trials/${encodeURIComponent(trial)}?${q}`;
}

/**
 * Hand one server message to its handler.
 * @param {object} msg  a parsed message
 * @param {{hello: Function, frame: Function, status: Function, error: Function,
 *          pong?: Function}} handlers
 * @throws {Error} on a message of another protocol version or of an unknown type
 */
export function dispatch(msg, handlers) {
  if (msg === null || typeof msg !== "object") {
    throw new Error(`expected a JSON object from the server, got ${JSON.stringify(msg)}`);
  }
  if (msg.v !== VERSION) {
    throw new Error(`expected protocol v = ${VERSION} from the server, got v = ${msg.v}`);
  }
  switch (msg.type) {
    case "hello":
      handlers.hello(msg);
      break;
    case "frame":
      handlers.frame(msg);
      break;
    case "status":
      handlers.status(msg);
      break;
    case "error":
      handlers.error(msg);
      break;
    case "pong":
      if (handlers.pong) handlers.pong(msg);
      break;
    default:
      throw new Error(`unknown message type ${JSON.stringify(msg.type)} from the server`);
  }
}

/**
 * One trial's websocket that reconnects by itself (backing off) until the trial is over or
 * the server refuses for good.
 *
 * Handlers: `hello`, `frame`, `status`, `error` (as `dispatch`), and
 * `connection({open, final, retryIn, reason})` on every change of the connection.
 *
 * Heartbeat: while open, a `ping` goes out whenever nothing was sent for a quarter of the
 * server's `heartbeat` (from `hello`), so that a page that stops running (a frozen tab, a
 * stopped process) is told from an idle one. A hidden tab whose timers the browser slows
 * below that may be counted as gone; it rejoins when it runs again.
 */
export class TrialSocket {
  /**
   * @param {string} url  from `socketUrl`
   * @param {object} handlers
   */
  constructor(url, handlers) {
    this.url = url;
    this.handlers = handlers;
    this.ws = null;
    this.seq = 0;
    this.final = false;
    this.lastError = null;
    this.attempt = 0;
    this.timer = null;
    this.heartbeat = DEFAULT_HEARTBEAT; // s
    this.sentAt = 0; // performance.now() of the last message sent
    this.pinger = null;
  }

  /** Whether messages can be sent now. */
  get open() {
    return this.ws !== null && this.ws.readyState === WebSocket.OPEN;
  }

  /** Open the connection (again). */
  connect() {
    clearTimeout(this.timer);
    this.lastError = null;
    const ws = new WebSocket(this.url);
    this.ws = ws;
    ws.addEventListener("open", () => {
      this.attempt = 0;
      this.sentAt = performance.now();
      clearInterval(this.pinger);
      this.pinger = setInterval(() => this.keepAlive(), 50);
      this.handlers.connection({ open: true, final: false, retryIn: 0, reason: "" });
    });
    ws.addEventListener("message", ({ data }) => {
      const msg = JSON.parse(data);
      if (msg.type === "error") this.lastError = msg;
      if (msg.type === "hello" && typeof msg.heartbeat === "number") this.heartbeat = msg.heartbeat;
      dispatch(msg, this.handlers);
    });
    ws.addEventListener("close", (event) => this.closed(ws, event));
  }

  closed(ws, event) {
    if (ws !== this.ws) return;
    this.ws = null;
    clearInterval(this.pinger);
    const code = this.lastError?.code;
    const over = event.code === 1000 && /finished|interrupted/.test(event.reason);
    this.final = this.final || over || FINAL_ERRORS.has(code);
    let retryIn = 0;
    if (!this.final) {
      // "busy": a reloaded page's previous connection is still being closed; come back soon.
      retryIn = code === "busy" ? 250 : Math.min(5000, 400 * 2 ** this.attempt);
      this.attempt += 1;
      this.timer = setTimeout(() => this.connect(), retryIn);
    }
    this.handlers.connection({
      open: false,
      final: this.final,
      retryIn,
      reason: this.lastError?.message ?? event.reason ?? "",
    });
  }

  /**
   * Send a velocity command u_h (m/s).
   * @param {number} vx
   * @param {number} vy
   * @returns {number} its seq, or -1 when not connected
   */
  sendCommand(vx, vy) {
    if (!this.open) return -1;
    const seq = this.seq++;
    this.ws.send(JSON.stringify({ type: "command", v: VERSION, seq, vx, vy }));
    this.sentAt = performance.now();
    return seq;
  }

  /** Send a ping; the server answers with a pong carrying the same id. */
  ping(id) {
    if (!this.open) return;
    const msg = id === undefined ? { type: "ping", v: VERSION } : { type: "ping", v: VERSION, id };
    this.ws.send(JSON.stringify(msg));
    this.sentAt = performance.now();
  }

  /** Ping if nothing was sent for a quarter of the heartbeat (runs every 50 ms). */
  keepAlive() {
    if (performance.now() - this.sentAt >= IDLE_FRACTION * this.heartbeat * 1000) this.ping();
  }

  /** Close for good (no reconnect). */
  close() {
    this.final = true;
    clearTimeout(this.timer);
    clearInterval(this.pinger);
    if (this.ws) this.ws.close(1000, "page closed");
  }
}

/**
 * Paces the commands of one input: a change goes out at once unless the last command left
 * less than `minInterval` ago (then it follows shortly); a held command is repeated before
 * the server's dead-man timeout would zero it; a zero is sent once, then nothing.
 */
export class CommandStream {
  /**
   * @param {TrialSocket} socket
   */
  constructor(socket) {
    this.socket = socket;
    this.vx = 0;
    this.vy = 0;
    this.sentAt = -Infinity;
    this.sentZero = true;
    this.pending = false;
    this.minInterval = 20; // ms
    this.keepAlive = 100; // ms
    this.timer = setInterval(() => this.tick(), 20);
  }

  /**
   * Fit the pacing to the server's limits (from `hello`).
   * @param {number} commandRate  most commands a second the server accepts
   * @param {number} deadman  seconds after which a held command counts as zero
   */
  configure(commandRate, deadman) {
    this.minInterval = Math.max(10, 2000 / commandRate); // half the allowed rate
    this.keepAlive = Math.max(this.minInterval, (deadman * 1000) / 3);
  }

  /**
   * The command now (m/s); zero when the input is released.
   * @param {number} vx
   * @param {number} vy
   */
  set(vx, vy) {
    if (vx === this.vx && vy === this.vy) return;
    this.vx = vx;
    this.vy = vy;
    const zero = vx === 0 && vy === 0;
    if (zero) {
      this.sentZero = false;
      this.flush(); // release: at once, whatever the pacing
      return;
    }
    this.pending = true;
    if (performance.now() - this.sentAt >= this.minInterval) this.flush();
  }

  flush() {
    const zero = this.vx === 0 && this.vy === 0;
    if (this.socket.sendCommand(this.vx, this.vy) >= 0) {
      this.sentAt = performance.now();
      this.pending = false;
      if (zero) this.sentZero = true;
    }
  }

  tick() {
    const zero = this.vx === 0 && this.vy === 0;
    const since = performance.now() - this.sentAt;
    if (zero) {
      if (!this.sentZero) this.flush();
    } else if ((this.pending && since >= this.minInterval) || since >= this.keepAlive) {
      this.flush();
    }
  }

  /** Stop pacing (the page is closing). */
  stop() {
    clearInterval(this.timer);
  }
}
