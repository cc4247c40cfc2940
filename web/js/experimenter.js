// The experimenter console: scenarios and their editor, creating trials and their
// participant links, a live view of the selected trial (every robot, the graph, z, q_r(t)),
// live plots, controls (start, pause, resume, stop, emergency stop: also Escape), live
// parameters, and the trials with their metrics, downloads and figures.
// One app object; drawing on requestAnimationFrame from the newest frame.

import { Api, ApiError } from "./api.js";
import { ScenarioEditor } from "./editor.js";
import { FieldView, Trail } from "./field.js";
import { LinksPanel } from "./links.js";
import { LoadView } from "./load.js";
import { StripChart } from "./plot.js";
import { TrialSocket, socketUrl } from "./protocol.js";
import { errors, recordedFrames } from "./recorded.js";
import { $, setError } from "./dom.js";
import { markDegraded } from "./degraded.js";

const TOKEN_KEY = "hrn-experimenter-token";
const FIGURES = [
  ["trajectories", "Trajectories of q_i and z"],
  ["positions", "x(t) and y(t)"],
  ["input", "Human input u_h(t)"],
  ["energy", "Energy balance"],
];
const LIVE_STATES = new Set(["created", "running", "paused"]);

function fmt(v, digits = 1) {
  if (v === null || v === undefined) return "—";
  if (typeof v === "number") return Number.isInteger(v) ? String(v) : v.toFixed(digits);
  return String(v);
}

/**
 * Parse the overrides box: one `field = value` a line; values are JSON when they parse
 * (numbers, lists, true/false), else text.
 * @param {string} text
 * @returns {object}
 * @throws {Error} naming the line that is not `field = value`
 */
export function parseOverrides(text) {
  const out = {};
  text.split("\n").forEach((line, i) => {
    const s = line.trim();
    if (!s || s.startsWith("#")) return;
    const eq = s.indexOf("=");
    if (eq <= 0) throw new Error(`line ${i + 1}: expected field = value, got ${JSON.stringify(s)}`);
    const key = s.slice(0, eq).trim();
    const raw = s.slice(eq + 1).trim();
    let value;
    try {
      value = JSON.parse(raw);
    } catch {
      value = raw.replace(/^["']|["']$/g, "");
    }
    out[key] = value;
  });
  return out;
}

/** The console's one app object. */
class ExperimenterApp {
  constructor() {
    const params = new URLSearchParams(window.location.search);
    this.observer = params.get("role") === "observer";
    this.observerTrial = params.get("trial");
    const given = params.get("token");
    if (given && !this.observer) {
      localStorage.setItem(TOKEN_KEY, given);
      params.delete("token");
      const rest = params.toString();
      history.replaceState(null, "", `${location.pathname}${rest ? `?${rest}` : ""}${location.hash}`);
    }
    this.token = this.observer ? given : localStorage.getItem(TOKEN_KEY);
    this.api = new Api(this.token ?? "");
    this.editor = new ScenarioEditor($("editor"));
    this.view = new FieldView($("ex-static"), $("ex-dynamic"), { margin: 12 });
    this.plots = {
      error: new StripChart($("plot-error"), {
        title: "error",
        unit: "m",
        series: [
          { label: "|z − q_r|", colour: "#1f4fd1" },
          { label: "max |q_i − q_r|", colour: "#7a7a7a" },
        ],
      }),
      input: new StripChart($("plot-input"), {
        title: "u_h",
        unit: "m/s",
        zeroLine: true,
        series: [
          { label: "x", colour: "#1b2430" },
          { label: "y", colour: "#7a7a7a", dash: [4, 3] },
        ],
      }),
      energy: new StripChart($("plot-energy"), {
        title: "energy",
        unit: "m²",
        zeroLine: true,
        series: [
          { label: "S − S0", colour: "#2ca02c" },
          { label: "W", colour: "#1b2430" },
        ],
      }),
    };
    this.scenarios = [];
    this.trials = new Map(); // id -> the API's view
    this.selected = null; // trial id
    this.socket = null;
    this.hello = null;
    this.frame = null;
    this.trail = new Trail(60);
    this.dirty = false;
    this.figureUrls = [];
    this.figuresFor = null; // "id:state:compare" the figures shown were drawn for
    this.rows = new Map(); // id -> table row
    this.load = new LoadView($("load"), $("load-warning"), this.api);
    this.links = new LinksPanel($("links-panel"), (changes) =>
      this.api.post(`/api/trials/${this.selected}/params`, changes),
    );
  }

  start() {
    this.wire();
    requestAnimationFrame(() => this.paint());
    if (this.observer) {
      document.body.classList.add("observer");
      this.select(this.observerTrial, { state: "running" });
      return;
    }
    if (!this.token) this.askToken("");
    else this.boot();
  }

  // -- token ---------------------------------------------------------------------------------

  askToken(message) {
    const dialog = $("token-dialog");
    setError($("token-error"), message);
    if (!dialog.open) dialog.showModal();
    $("token-input").focus();
  }

  async boot() {
    try {
      await this.loadScenarios();
    } catch (err) {
      if (err instanceof ApiError && (err.status === 401 || err.status === 403)) {
        localStorage.removeItem(TOKEN_KEY);
        this.askToken(err.text);
        return;
      }
      this.status(`cannot load scenarios: ${err.message}`, true);
      return;
    }
    this.status("connected", false);
    await this.refreshTrials();
    this.poll = setInterval(() => this.refreshTrials(), 1500);
  }

  status(text, bad) {
    const el = $("connection");
    el.textContent = text;
    el.classList.toggle("bad", bad);
  }

  // -- events --------------------------------------------------------------------------------

  wire() {
    $("token-form").addEventListener("submit", (e) => {
      e.preventDefault();
      const token = $("token-input").value.trim();
      if (!token) {
        setError($("token-error"), "the token is empty");
        return;
      }
      this.token = token;
      this.api = new Api(token);
      localStorage.setItem(TOKEN_KEY, token);
      $("token-dialog").close();
      this.boot();
    });
    $("token-dialog").addEventListener("cancel", (e) => {
      if (!this.token) e.preventDefault(); // the console cannot work without it
    });
    window.addEventListener("keydown", (e) => {
      if (e.key === "Escape" && !this.observer) {
        e.preventDefault();
        this.estopAll();
      }
    });
    $("estop-all").addEventListener("click", () => this.estopAll());
    $("trial-form").addEventListener("submit", (e) => {
      e.preventDefault();
      this.createTrial();
    });
    $("tf-copy").addEventListener("click", () => this.copyLink());
    $("editor").addEventListener("submit", (e) => {
      e.preventDefault();
      this.saveScenario();
    });
    $("editor-validate").addEventListener("click", () => this.validateScenario());
    $("editor-close").addEventListener("click", () => {
      $("editor").hidden = true;
    });
    for (const action of ["start", "pause", "resume", "stop"]) {
      $(`act-${action}`).addEventListener("click", () => this.act(action));
    }
    $("act-estop").addEventListener("click", () => this.act("estop"));
    $("params").addEventListener("submit", (e) => {
      e.preventDefault();
      const key = e.submitter?.dataset.param;
      if (key) this.setParam(key);
    });
    $("compare-with").addEventListener("change", () => this.showResults(true));
    window.addEventListener("resize", () => {
      this.view.resize();
      this.dirty = true;
      for (const p of Object.values(this.plots)) p.dirty = true;
    });
    window.addEventListener("error", (e) => this.status(`error: ${e.message}`, true));
    window.addEventListener("unhandledrejection", (e) =>
      this.status(`error: ${e.reason?.message ?? e.reason}`, true),
    );
  }

  // -- scenarios -----------------------------------------------------------------------------

  async loadScenarios() {
    this.scenarios = await this.api.get("/api/scenarios");
    const list = $("scenario-list");
    list.replaceChildren();
    const select = $("tf-scenario");
    const chosen = select.value;
    select.replaceChildren();
    for (const s of this.scenarios) {
      const li = document.createElement("li");
      const button = document.createElement("button");
      button.type = "button";
      button.className = "link";
      button.textContent = s.name;
      button.addEventListener("click", () => this.openEditor(s.name));
      const tags = document.createElement("span");
      tags.className = "tags";
      tags.textContent = [s.read_only ? "shipped" : "yours", s.valid ? "" : "invalid"]
        .filter(Boolean)
        .join(" · ");
      const desc = document.createElement("span");
      desc.className = "hint";
      desc.textContent = s.description;
      li.append(button, tags, desc);
      list.append(li);
      if (s.valid) {
        const opt = document.createElement("option");
        opt.value = opt.textContent = s.name;
        select.append(opt);
      }
    }
    if (chosen) select.value = chosen;
  }

  async openEditor(name) {
    const form = $("editor");
    try {
      const got = await this.api.get(`/api/scenarios/${encodeURIComponent(name)}`);
      const resolved = (await this.api.post("/api/scenarios/validate", got.scenario)).scenario;
      this.editor.load(got.scenario, resolved, got.read_only);
      this.editing = { name, readOnly: got.read_only };
      $("editor-title").textContent = `Edit ${name}`;
      $("editor-note").textContent = got.read_only
        ? "Shipped and read-only: change its name to save a copy."
        : "Empty fields take their default (shown greyed).";
      $("editor-status").textContent = "";
      form.hidden = false;
      form.scrollIntoView({ block: "nearest" });
    } catch (err) {
      this.status(`cannot open ${name}: ${err.message}`, true);
    }
  }

  editorDocument() {
    try {
      return this.editor.value();
    } catch (err) {
      if (err.problems) return null; // shown at the fields
      throw err;
    }
  }

  async validateScenario() {
    const doc = this.editorDocument();
    if (!doc) return;
    this.editor.clearProblems();
    try {
      await this.api.post("/api/scenarios/validate", doc);
      $("editor-status").textContent = "Valid.";
    } catch (err) {
      this.editorFailed(err);
    }
  }

  async saveScenario() {
    const doc = this.editorDocument();
    if (!doc) return;
    this.editor.clearProblems();
    const name = doc.name ?? this.editing?.name;
    if (!name) {
      this.editor.showProblems([{ field: "name", value: null, message: "a scenario needs a name" }]);
      return;
    }
    try {
      await this.api.put(`/api/scenarios/${encodeURIComponent(name)}`, doc);
      $("editor-status").textContent = `Saved as ${name}.`;
      await this.loadScenarios();
      this.editing = { name, readOnly: false };
    } catch (err) {
      if (err instanceof ApiError && err.status === 403) {
        this.editor.showProblems([{ field: "name", value: name, message: err.text }]);
        return;
      }
      this.editorFailed(err);
    }
  }

  editorFailed(err) {
    $("editor-status").textContent = "";
    if (err instanceof ApiError && err.problems.length) this.editor.showProblems(err.problems);
    else this.editor.showProblems([{ field: "", value: null, message: err.message }]);
  }

  // -- creating a trial ----------------------------------------------------------------------

  async createTrial() {
    const fields = ["scenario", "participant", "condition", "overrides", "operator"];
    for (const f of fields) setError($(`tf-${f}-error`), "");
    setError($("tf-error"), "");
    let overrides;
    try {
      overrides = parseOverrides($("tf-overrides").value);
    } catch (err) {
      setError($("tf-overrides-error"), err.message);
      $("tf-overrides").focus();
      return;
    }
    const body = { scenario: $("tf-scenario").value, overrides };
    for (const f of ["participant", "condition", "operator"]) {
      const v = $(`tf-${f}`).value.trim();
      if (v) body[f] = v;
    }
    body.autostart = $("tf-autostart").checked;
    $("tf-create").disabled = true;
    try {
      const trial = await this.api.post("/api/trials", body);
      $("tf-url").value = trial.participant_url;
      $("tf-open").href = trial.participant_url;
      $("tf-copied").textContent = "";
      $("tf-link").hidden = false;
      this.trials.set(trial.id, trial);
      await this.refreshTrials();
      this.select(trial.id);
    } catch (err) {
      this.createFailed(err, overrides);
    } finally {
      $("tf-create").disabled = false;
    }
  }

  createFailed(err, overrides) {
    if (!(err instanceof ApiError) || !err.problems.length) {
      setError($("tf-error"), err.message);
      return;
    }
    const general = [];
    for (const p of err.problems) {
      const text = `${p.field}: ${p.message}${p.value !== undefined && p.value !== null ? ` (got ${JSON.stringify(p.value)})` : ""}`;
      const top = p.field.split(".")[0];
      let target = null;
      if (["scenario", "participant", "condition", "operator"].includes(top)) target = top;
      else if (top === "overrides" || Object.keys(overrides).some((k) => p.field.startsWith(k) || k.startsWith(p.field)))
        target = "overrides";
      if (target) {
        const el = $(`tf-${target}-error`);
        setError(el, el.textContent ? `${el.textContent}\n${text}` : text);
        $(`tf-${target}`).setAttribute("aria-invalid", "true");
      } else general.push(text);
    }
    setError($("tf-error"), general.join("\n"));
  }

  async copyLink() {
    const input = $("tf-url");
    try {
      await navigator.clipboard.writeText(input.value);
      $("tf-copied").textContent = "Copied.";
    } catch {
      input.select();
      const ok = document.execCommand("copy");
      $("tf-copied").textContent = ok ? "Copied." : "Select the link and copy it (Ctrl+C).";
    }
  }

  // -- trials --------------------------------------------------------------------------------

  async refreshTrials() {
    this.load.api = this.api; // the token may have been given since
    this.load.refresh();
    let list;
    try {
      list = await this.api.get("/api/trials");
      setError($("trials-error"), "");
    } catch (err) {
      setError($("trials-error"), `cannot list trials: ${err.message}`);
      this.status("server unreachable", true);
      return;
    }
    this.status("connected", false);
    this.trials = new Map(list.map((t) => [t.id, t]));
    const body = $("trials-table").querySelector("tbody");
    for (const t of [...list].reverse()) {
      let row = this.rows.get(t.id);
      if (!row) {
        row = this.makeRow(t);
        this.rows.set(t.id, row);
      }
      body.append(row); // newest first
      const m = t.metrics ?? {};
      const cells = row.cells;
      cells[1].textContent = t.participant ?? "—";
      cells[2].textContent = t.condition ?? "—";
      cells[3].textContent = t.state;
      cells[3].dataset.state = t.state;
      markDegraded(row, cells[3], t.degraded);
      cells[4].textContent = fmt(m.arrival_time);
      cells[5].textContent = fmt(m.input_variation, 3);
      cells[6].textContent = fmt(m.input_reversals);
      row.classList.toggle("selected", t.id === this.selected);
      row.setAttribute("aria-selected", String(t.id === this.selected));
    }
    this.updateCompareOptions();
    if (this.selected && this.trials.has(this.selected)) this.trialChanged(this.trials.get(this.selected));
  }

  makeRow(t) {
    const row = document.createElement("tr");
    row.dataset.trial = t.id;
    const first = document.createElement("td");
    const button = document.createElement("button");
    button.type = "button";
    button.className = "link mono";
    button.textContent = t.id.slice(0, 8);
    button.title = `trial ${t.id} (${t.scenario}): select it`;
    button.setAttribute("aria-label", `trial ${t.id}`);
    button.addEventListener("click", () => this.select(t.id));
    first.append(button);
    row.append(first);
    for (let i = 0; i < 6; i++) row.append(document.createElement("td"));
    return row;
  }

  updateCompareOptions() {
    const select = $("compare-with");
    const chosen = select.value;
    select.replaceChildren(new Option("—", ""));
    for (const t of this.trials.values()) {
      if (t.id === this.selected || !t.ticks) continue;
      const label = [t.id, t.condition, t.participant].filter(Boolean).join(" · ");
      select.append(new Option(label, t.id));
    }
    select.value = [...select.options].some((o) => o.value === chosen) ? chosen : "";
  }

  /** Make a trial the one shown in the middle and right columns. */
  select(id, fallback = null) {
    const view = this.trials.get(id) ?? fallback;
    if (!view) return;
    if (this.selected !== id) {
      this.selected = id;
      this.closeLive();
      for (const p of Object.values(this.plots)) p.clear();
      this.frame = null;
      this.hello = null;
      this.liveMetrics = null;
      this.figuresFor = null;
      this.links.clear();
      $("trial-id").textContent = id;
      for (const [rid, row] of this.rows) row.classList.toggle("selected", rid === id);
      if (this.observer) this.openLive(id);
      else this.seed(id, view);
    }
    this.trialChanged(view);
  }

  /** A fresh view of the selected trial from the API (or its websocket). */
  trialChanged(view) {
    const state = view.state;
    const pill = $("trial-state");
    pill.textContent = view.pause_reason ? `${state} (${view.pause_reason})` : state;
    pill.dataset.state = state;
    $("trial-info").textContent = [view.scenario, view.participant, view.condition]
      .filter(Boolean)
      .join(" · ");
    $("act-start").disabled = state !== "created";
    $("act-pause").disabled = state !== "running";
    $("act-resume").disabled = state !== "paused";
    $("act-stop").disabled = !LIVE_STATES.has(state);
    $("act-estop").disabled = !(state === "running" || state === "paused");
    this.links.setTrial(view, LIVE_STATES.has(state));
    const params = view.params;
    for (const [id, key] of [["p-delay", "channel.delay"], ["p-gain", "operator.gain"]]) {
      const input = $(id);
      input.disabled = !LIVE_STATES.has(state);
      if (params && document.activeElement !== input) {
        input.value = JSON.stringify(params[key]);
      }
    }
    this.showResults(false);
  }

  // -- live view -----------------------------------------------------------------------------

  /**
   * What a trial recorded so far (its summary and samples): the live view's geometry and
   * newest state, and the plots' history; then, if it can still run, its live stream.
   */
  async seed(id, view) {
    this.note("Loading…");
    let summary;
    let csv;
    try {
      [summary, csv] = await Promise.all([
        this.api.get(`/api/trials/${id}/summary.json`),
        this.api.request("GET", `/api/trials/${id}/samples.csv`, { raw: true }).then((r) => r.text()),
      ]);
    } catch (err) {
      if (this.selected === id) this.note(`cannot load the trial's samples: ${err.message}`);
      return;
    }
    if (this.selected !== id) return;
    const sc = summary.scenario;
    this.onHello({
      field: sc.field,
      obstacles: sc.obstacles,
      reference: sc.reference.position,
      tolerance: sc.reference.tolerance,
      robots: { radius: sc.robots.radius, accessible: sc.robots.accessible, offsets: sc.robots.offsets },
      graph: sc.graph.edges,
      trail: [],
      t: 0,
    });
    const stride = Math.max(1, Math.round(this.plots.error.minDt / sc.sim.dt));
    const frames = recordedFrames(summary, csv, stride);
    for (const f of frames) this.onFrame(f);
    if (LIVE_STATES.has(view.state)) this.openLive(id);
    else this.note(frames.length ? `The trial is ${view.state}: the last recorded state.` : "");
  }

  openLive(id) {
    const role = this.observer ? "observer" : "experimenter";
    this.note("Connecting…");
    this.socket = new TrialSocket(socketUrl(id, role, this.token), {
      hello: (m) => this.onHello(m),
      frame: (m) => this.onFrame(m),
      status: (m) => this.onStatus(m),
      error: (m) => this.note(m.message),
      connection: (c) => {
        if (c.open) this.note("");
        else if (c.final) {
          this.note(c.reason || "The trial's stream has ended.");
          this.refreshTrials();
        } else this.note("Reconnecting…");
      },
    });
    this.socket.connect();
  }

  closeLive() {
    if (this.socket) this.socket.close();
    this.socket = null;
  }

  note(text) {
    $("live-note").textContent = text;
    $("live-note").hidden = !text;
  }

  onHello(m) {
    this.hello = m;
    this.view.setScene({
      field: m.field,
      obstacles: m.obstacles,
      reference: m.reference,
      tolerance: m.tolerance,
      showTolerance: true,
    });
    this.trail.reset(m.trail ?? [], m.t);
    this.links.setGraph(m.graph);
    this.dirty = true;
  }

  onFrame(m) {
    this.frame = m;
    if (m.z) this.trail.push(m.t, m.z);
    const err = errors(m, this.hello?.reference); // against q_r(t) when it moves
    if (err) this.plots.error.push(m.t, err);
    this.plots.input.push(m.t, [m.u[0], m.u[1]]);
    if (m.energy) {
      const e = m.energy;
      this.plots.energy.push(m.t, [e.S_rob + e.S_ch - e.S0, e.W]);
    }
    if (m.metrics) this.liveMetrics = m.metrics;
    if (m.links) this.links.update(m.links);
    this.dirty = true;
  }

  onStatus(m) {
    const view = this.trials.get(this.selected) ?? {};
    this.trialChanged({
      ...view,
      state: m.state,
      pause_reason: m.state === "paused" ? m.reason : null,
      t: m.t,
    });
    this.refreshTrials();
  }

  paint() {
    requestAnimationFrame(() => this.paint());
    for (const p of Object.values(this.plots)) p.draw();
    if (!this.dirty || !this.hello) return;
    this.dirty = false;
    const f = this.frame;
    const r = this.hello.robots;
    this.view.drawDynamic({
      z: f?.z ?? null,
      qr: f?.qr ?? null,
      trail: this.trail.points,
      arrow: null,
      robots: f?.eta && r
        ? { eta: f.eta, q: f.q, radius: r.radius, accessible: r.accessible, broken: this.links.broken }
        : null,
      edges: this.hello.graph,
    });
    if (f) $("trial-info").dataset.t = f.t.toFixed(2);
  }

  // -- controls ------------------------------------------------------------------------------

  async act(action) {
    const id = this.selected;
    if (!id) return;
    setError($("trial-error"), "");
    try {
      const view = await this.api.post(`/api/trials/${id}/${action}`);
      this.trials.set(id, view);
      this.trialChanged(view);
    } catch (err) {
      setError($("trial-error"), err.message);
    }
    this.refreshTrials();
  }

  async estopAll() {
    const button = $("estop-all");
    button.classList.add("pressed");
    setTimeout(() => button.classList.remove("pressed"), 600);
    const said = $("estop-status");
    try {
      const got = await this.api.post("/api/estop");
      said.textContent = got.stopped.length
        ? `Emergency stop: ${got.stopped.join(", ")}`
        : "Emergency stop: nothing was running";
      said.classList.remove("bad");
    } catch (err) {
      said.textContent = `EMERGENCY STOP FAILED: ${err.message}`;
      said.classList.add("bad");
    }
    said.hidden = false;
    clearTimeout(this.estopTimer);
    this.estopTimer = setTimeout(() => {
      said.hidden = true;
    }, 15_000);
    this.refreshTrials();
  }

  async setParam(key) {
    const id = this.selected;
    const inputId = key === "channel.delay" ? "p-delay" : "p-gain";
    const input = $(inputId);
    const error = $(`${inputId}-error`);
    setError(error, "");
    input.removeAttribute("aria-invalid");
    let value;
    try {
      value = JSON.parse(input.value);
    } catch {
      setError(error, `${key}: expected a number (or a JSON list, one per edge), got ${JSON.stringify(input.value)}`);
      input.setAttribute("aria-invalid", "true");
      return;
    }
    try {
      const got = await this.api.post(`/api/trials/${id}/params`, { [key]: value });
      const a = got.applied[0];
      setError(error, "");
      error.hidden = false;
      error.classList.add("ok");
      error.textContent = `set at t = ${a.t.toFixed(2)} s (was ${JSON.stringify(a.previous)})`;
      setTimeout(() => {
        error.classList.remove("ok");
        setError(error, "");
      }, 4000);
    } catch (err) {
      const p = err instanceof ApiError ? err.problems.find((q) => q.field === key) : null;
      setError(error, p ? `${p.field}: ${p.message}` : err.message);
      input.setAttribute("aria-invalid", "true");
    }
  }

  // -- results -------------------------------------------------------------------------------

  showResults(force) {
    const view = this.trials.get(this.selected);
    if (!view) return;
    $("results-id").textContent = this.selected;
    const m = (LIVE_STATES.has(view.state) ? this.liveMetrics : null) ?? view.metrics ?? {};
    const items = [
      ["arrival time", m.arrival_time, "s", 2],
      ["z arrival time", m.z_arrival_time, "s", 2],
      ["final max error", m.final_max_error, "m", 4],
      ["input variation", m.input_variation, "m/s", 3],
      ["input reversals", m.input_reversals, "", 0],
      ["input integral", m.input_integral, "m", 3],
      ["passivity excess", m.passivity_excess, "", 6],
      ["duration", m.duration, "s", 1],
    ];
    const dl = $("metrics");
    dl.replaceChildren();
    for (const [name, v, unit, d] of items) {
      const dt = document.createElement("dt");
      dt.textContent = name;
      const dd = document.createElement("dd");
      dd.textContent = v === null || v === undefined ? "—" : `${fmt(v, d)}${unit ? ` ${unit}` : ""}`;
      dl.append(dt, dd);
    }
    this.showDownloads(view);
    const other = $("compare-with").value;
    const key = `${view.id}:${view.state}:${other}`;
    const drawable = view.ticks > 0 && !LIVE_STATES.has(view.state);
    if (!drawable) {
      if (this.figuresFor !== key) this.clearFigures(view.ticks > 0 ? "Figures are drawn when the trial ends." : "No samples yet.");
      this.figuresFor = key;
      return;
    }
    if (!force && this.figuresFor === key) return;
    this.figuresFor = key;
    this.loadFigures(view, other);
  }

  showDownloads(view) {
    const box = $("downloads");
    if (box.dataset.trial === `${view.id}:${view.ticks > 0}:${$("compare-with").value}`) return;
    box.dataset.trial = `${view.id}:${view.ticks > 0}:${$("compare-with").value}`;
    box.replaceChildren();
    const files = [
      [`/api/trials/${view.id}/samples.csv`, `${view.id}-samples.csv`, "samples.csv"],
      [`/api/trials/${view.id}/summary.json`, `${view.id}-summary.json`, "summary.json"],
    ];
    if (view.ticks > 0) {
      for (const [name] of FIGURES) {
        files.push([`/api/trials/${view.id}/figures/${name}.png`, `${view.id}-${name}.png`, `${name}.png`]);
      }
      const other = $("compare-with").value;
      if (other) files.push([`/api/trials/${view.id}/compare/${other}.png`, `${view.id}-vs-${other}.png`, "compare.png"]);
    }
    for (const [path, filename, label] of files) {
      const b = document.createElement("button");
      b.type = "button";
      b.className = "small";
      b.textContent = label;
      b.title = `Download ${filename}`;
      b.addEventListener("click", async () => {
        try {
          await this.api.download(path, filename);
        } catch (err) {
          setError($("results-error"), err.message);
        }
      });
      box.append(b);
    }
  }

  clearFigures(text) {
    for (const url of this.figureUrls) URL.revokeObjectURL(url);
    this.figureUrls = [];
    const box = $("figures");
    box.replaceChildren();
    if (text) {
      const p = document.createElement("p");
      p.className = "hint";
      p.textContent = text;
      box.append(p);
    }
  }

  async loadFigures(view, other) {
    this.clearFigures("Drawing figures…");
    setError($("results-error"), "");
    const wanted = other
      ? [[`/api/trials/${view.id}/compare/${other}.png`, `${view.id} compared with ${other}`, "compare"]]
      : [];
    for (const [name, title] of FIGURES) wanted.push([`/api/trials/${view.id}/figures/${name}.png`, title, name]);
    const images = [];
    try {
      for (const [path, title, name] of wanted) {
        const url = URL.createObjectURL(await this.api.blob(path));
        images.push([url, title, name]);
      }
    } catch (err) {
      for (const [url] of images) URL.revokeObjectURL(url);
      this.clearFigures("");
      setError($("results-error"), `cannot draw the figures: ${err.message}`);
      return;
    }
    if (this.selected !== view.id) {
      for (const [url] of images) URL.revokeObjectURL(url);
      return;
    }
    this.clearFigures("");
    this.figureUrls = images.map(([url]) => url);
    for (const [url, title, name] of images) {
      const fig = document.createElement("figure");
      fig.dataset.figure = name;
      const img = document.createElement("img");
      img.src = url;
      img.alt = title;
      const cap = document.createElement("figcaption");
      const link = document.createElement("a");
      link.href = url;
      link.target = "_blank";
      link.rel = "noopener";
      link.textContent = title;
      cap.append(link);
      fig.append(img, cap);
      $("figures").append(fig);
    }
  }
}

const app = new ExperimenterApp();
window.hrnExperimenter = app; // the one app object
app.start();
