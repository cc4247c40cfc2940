// The experimenter console: a live view of the selected trial (every robot, the graph, z,
// q_r(t)), live plots, links, and the trials list. The controls (start, pause, resume, stop,
// emergency stop: also Escape; the live parameters: controls.js), the scenarios and their
// editor (scenarios.js), the trial form (trialform.js) and the results (results.js) are
// panels of its one app object; drawing on requestAnimationFrame from the newest frame.

import { Api, ApiError } from "./api.js";
import { FieldView, Trail } from "./field.js";
import { LinksPanel } from "./links.js";
import { LoadView } from "./load.js";
import { StripChart } from "./plot.js";
import { TrialSocket, socketUrl } from "./protocol.js";
import { errors, recordedFrames } from "./recorded.js";
import { LIVE_STATES, ResultsPanel, fmt } from "./results.js";
import { ScenarioPanel } from "./scenarios.js";
import { ControlsPanel } from "./controls.js";
import { TrialForm } from "./trialform.js";
import { $, setError } from "./dom.js";
import { markDegraded } from "./degraded.js";

const TOKEN_KEY = "hrn-experimenter-token";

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
    this.scenarios = new ScenarioPanel(() => this.api, (text, bad) => this.status(text, bad));
    this.trials = new Map(); // id -> the API's view
    this.selected = null; // trial id
    this.socket = null;
    this.hello = null;
    this.frame = null;
    this.trail = new Trail(60);
    this.dirty = false;
    this.results = new ResultsPanel(() => this.api, () => this.selected);
    this.form = new TrialForm(
      () => this.api,
      async (trial) => {
        this.trials.set(trial.id, trial);
        await this.refreshTrials();
        this.select(trial.id);
      },
    );
    this.rows = new Map(); // id -> table row
    this.load = new LoadView($("load"), $("load-warning"), this.api);
    this.links = new LinksPanel($("links-panel"), (changes) =>
      this.api.post(`/api/trials/${this.selected}/params`, changes),
    );
    this.controls = new ControlsPanel({
      api: () => this.api,
      selected: () => this.selected,
      changed: (id, view) => {
        this.trials.set(id, view);
        this.trialChanged(view);
      },
      refresh: () => this.refreshTrials(),
      observer: this.observer,
    });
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
      await this.scenarios.load();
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
    this.controls.wire();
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
      this.results.forget();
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

  showResults(force) {
    const view = this.trials.get(this.selected);
    if (view) this.results.show(view, this.liveMetrics, force);
  }
}

const app = new ExperimenterApp();
window.hrnExperimenter = app; // the one app object
app.start();
