// The console's Sweeps view: a simple sweep form (a scenario of the library, up to two grid
// keys with their values, a fixed duration, the kinematic plant), the server's sweeps (their
// state, polled while one runs), the selected sweep's progress and, once done, its map
// (GET /api/sweeps/{id}/map.png, the figure hrn plot draws) with the measure and axes to
// choose, and its results.csv. Its own module beside experimenter.js (REST: server/api/
// sweeps.py); it borrows that page's REST client (the token).

import { $, setError } from "./dom.js";

/** How often the sweeps are refreshed while one runs (ms). */
const SWEEPS_POLL = 1000;
/** results.csv's columns that are neither a swept key nor a measure. */
const BOOKKEEPING = ["run", "hash", "path", "reason"];
/** The measure a done sweep's map opens on (it falls back to the first when missing). */
const FIRST_MEASURE = "arrival_time";

/**
 * A value typed in the form: a number, true/false or null as JSON reads them, else the
 * text itself (a word such as scattering).
 * @param {string} text
 */
export function parseValue(text) {
  try {
    const v = JSON.parse(text);
    if (typeof v !== "object" || v === null) return v;
  } catch {
    /* a word */
  }
  return text;
}

/** Comma-separated values, each parsed; empty pieces dropped. */
export function parseValues(text) {
  return text
    .split(",")
    .map((t) => t.trim())
    .filter((t) => t !== "")
    .map(parseValue);
}

function seconds(s) {
  if (s === null || s === undefined) return "—";
  if (s < 90) return `${Math.round(s)} s`;
  return `${(s / 60).toFixed(1)} min`;
}

/** The Sweeps view of the console. */
export class SweepsView {
  /** @param {() => import("./api.js").Api} api  the console's REST client, when asked */
  constructor(api) {
    this.api = api;
    this.sweeps = [];
    this.selected = null; // sweep id
    this.shown = null; // the id whose map form is filled
    this.poll = null;
    this.mapUrl = null;
    this.visible = false;
  }

  start() {
    $("tab-sweeps").addEventListener("click", () => this.show(true));
    $("tab-trials").addEventListener("click", () => this.show(false));
    $("tab-studies").addEventListener("click", () => this.show(false));
    $("sweep-form").addEventListener("submit", (e) => {
      e.preventDefault();
      this.submit();
    });
    for (const id of ["sw-values1", "sw-values2", "sw-key2"]) {
      $(id).addEventListener("input", () => this.count());
    }
    for (const id of ["map-measure", "map-x", "map-y", "map-facet"]) {
      $(id).addEventListener("change", () => this.drawMap());
    }
    $("sweep-csv").addEventListener("click", () => this.download());
    window.addEventListener("hashchange", () => {
      if (location.hash === "#sweeps") this.show(true, false);
    });
    if (location.hash === "#sweeps") this.show(true, false);
    this.count();
  }

  /** Show (or leave) the Sweeps view; the other tabs' own modules show theirs. */
  show(on, setHash = true) {
    this.visible = on;
    $("sweeps-view").hidden = !on;
    $("tab-sweeps").setAttribute("aria-selected", String(on));
    clearInterval(this.poll);
    this.poll = null;
    if (!on) return;
    $("trials-view").hidden = true;
    $("studies-view").hidden = true;
    $("tab-trials").setAttribute("aria-selected", "false");
    $("tab-studies").setAttribute("aria-selected", "false");
    if (setHash) history.replaceState(null, "", `${location.pathname}${location.search}#sweeps`);
    this.loadScenarios();
    this.refresh();
  }

  async loadScenarios() {
    const select = $("sw-scenario");
    const chosen = select.value;
    let list;
    try {
      list = await this.api().get("/api/scenarios");
    } catch (err) {
      setError($("sw-error"), `cannot list scenarios: ${err.message}`);
      return;
    }
    select.replaceChildren();
    for (const s of list) {
      const o = document.createElement("option");
      o.value = o.textContent = s.name;
      select.append(o);
    }
    select.value = chosen || (list.some((s) => s.name === "paper-delay") ? "paper-delay" : list[0]?.name ?? "");
  }

  // -- the form --------------------------------------------------------------------------------

  /** The sweep document the form describes, or throws with the field to blame. */
  document() {
    const grid = {};
    for (const k of [1, 2]) {
      const key = $(`sw-key${k}`).value.trim();
      const values = parseValues($(`sw-values${k}`).value);
      if (!key && !values.length && k === 2) continue;
      if (!key) throw Object.assign(new Error("a dotted key, e.g. channel.delay"), { field: `sw-key${k}` });
      if (key in grid) throw Object.assign(new Error(`${key} is already the first key`), { field: `sw-key${k}` });
      if (!values.length) throw Object.assign(new Error("at least one value"), { field: `sw-values${k}` });
      grid[key] = values;
    }
    const duration = Number($("sw-duration").value);
    if (!$("sw-duration").value.trim() || !Number.isFinite(duration) || duration <= 0) {
      throw Object.assign(new Error("a duration in seconds, > 0"), { field: "sw-duration" });
    }
    const fixed = { "sim.duration": duration };
    if ($("sw-kinematic").checked) fixed["sim.plant"] = "kinematic";
    return { scenario: $("sw-scenario").value, fixed, grid };
  }

  count() {
    const n = [1, 2]
      .map((k) => ($(`sw-key${k}`).value.trim() ? parseValues($(`sw-values${k}`).value).length : 1))
      .reduce((a, b) => a * b, 1);
    $("sw-count").textContent = `${n} run${n === 1 ? "" : "s"}`;
  }

  clearErrors() {
    for (const el of document.querySelectorAll("#sweep-form .field-error")) setError(el, "");
    for (const el of document.querySelectorAll("#sweep-form [aria-invalid]")) el.removeAttribute("aria-invalid");
    setError($("sw-error"), "");
  }

  fieldError(id, text) {
    setError($(`${id}-error`), text);
    $(id).setAttribute("aria-invalid", "true");
  }

  /** The field of the form a server's problem is about, if any. */
  fieldOf(problem, doc) {
    const f = problem.field;
    if (f === "scenario") return "sw-scenario";
    if (f === "sim.duration" || f === "fixed.sim.duration") return "sw-duration";
    const keys = Object.keys(doc.grid);
    for (const [i, key] of keys.entries()) {
      if (f === key || f === `grid.${key}` || f.startsWith(`${key}.`) || f.startsWith(`grid.${key}.`)) {
        return `sw-values${i + 1}`;
      }
    }
    return null;
  }

  async submit() {
    this.clearErrors();
    let doc;
    try {
      doc = this.document();
    } catch (err) {
      this.fieldError(err.field, err.message);
      return;
    }
    $("sw-run").disabled = true;
    try {
      const started = await this.api().post("/api/sweeps", doc);
      this.selected = started.id;
      this.shown = null;
    } catch (err) {
      const loose = [];
      for (const p of err.problems) {
        const id = this.fieldOf(p, doc);
        if (id) this.fieldError(id, `${p.field}: ${p.message} (got ${JSON.stringify(p.value)})`);
        else loose.push(`${p.field}: ${p.message}`);
      }
      if (!err.problems.length) loose.push(err.text ?? err.message);
      setError($("sw-error"), loose.join("; "));
    } finally {
      $("sw-run").disabled = false;
    }
    await this.refresh();
  }

  // -- the sweeps ------------------------------------------------------------------------------

  async refresh() {
    try {
      this.sweeps = await this.api().get("/api/sweeps");
      setError($("sweeps-error"), "");
    } catch (err) {
      setError($("sweeps-error"), `cannot list sweeps: ${err.message}`);
      return;
    }
    this.fillTable();
    const running = this.sweeps.some((s) => s.state === "running");
    if (running && this.visible && this.poll === null) {
      this.poll = setInterval(() => this.refresh(), SWEEPS_POLL);
    } else if (!running && this.poll !== null) {
      clearInterval(this.poll);
      this.poll = null;
    }
    if (this.selected === null && this.sweeps.length) this.selected = this.sweeps[0].id;
    const s = this.sweeps.find((x) => x.id === this.selected);
    if (s) await this.showSweep(s);
  }

  fillTable() {
    const body = $("sweeps-table").tBodies[0];
    body.replaceChildren();
    $("sweeps-empty").hidden = this.sweeps.length > 0;
    for (const s of this.sweeps) {
      const row = body.insertRow();
      row.dataset.sweep = s.id;
      row.setAttribute("aria-selected", String(s.id === this.selected));
      row.tabIndex = 0;
      for (const text of [s.id, s.scenario, s.keys.join(" × "), s.state, `${s.done}/${s.total}`]) {
        row.insertCell().textContent = text;
      }
      row.cells[3].dataset.state = s.state;
      const pick = () => {
        this.selected = s.id;
        this.shown = null;
        this.refresh();
      };
      row.addEventListener("click", pick);
      row.addEventListener("keydown", (e) => {
        if (e.key === "Enter") pick();
      });
    }
  }

  async showSweep(s) {
    $("sweep-panel").hidden = false;
    $("sweep-id").textContent = s.id;
    const pill = $("sweep-state");
    pill.textContent = s.state;
    pill.dataset.state = s.state;
    const bar = $("sweep-progress");
    bar.max = Math.max(1, s.total);
    bar.value = s.done;
    const rate = s.rate ? `${s.rate.toFixed(1)} runs/s` : "no rate yet";
    $("sweep-info").textContent =
      `${s.scenario}: ${s.done} of ${s.total} runs` +
      (s.cached ? ` (${s.cached} cached)` : "") +
      (s.state === "running" ? `, ${rate}, ${seconds(s.eta)} left` : s.state === "done" ? `, ${rate}` : "");
    setError($("sweep-error"), s.state === "failed" ? s.error : "");
    const done = s.state === "done";
    $("map-form").hidden = !done;
    $("sweep-figure").hidden = !done;
    if (!done) {
      this.shown = null;
      return;
    }
    if (this.shown !== s.id) {
      this.shown = s.id;
      await this.fillMapForm(s);
      await this.drawMap();
    }
  }

  /** The measure and axis choices of a done sweep (its measures from results.csv's header). */
  async fillMapForm(s) {
    let header = [];
    try {
      const text = await (await this.api().blob(`/api/sweeps/${s.id}/results.csv`)).text();
      header = text.split("\n", 1)[0].split(",");
    } catch (err) {
      setError($("map-error"), err.message);
      return;
    }
    const measures = header.filter((c) => !BOOKKEEPING.includes(c) && !s.keys.includes(c));
    const fill = (id, options, value) => {
      const select = $(id);
      select.replaceChildren();
      for (const [v, label] of options) {
        const o = document.createElement("option");
        o.value = v;
        o.textContent = label;
        select.append(o);
      }
      select.value = value;
    };
    const none = ["", "—"];
    const keyed = s.keys.map((k) => [k, k]);
    fill("map-measure", measures.map((m) => [m, m]), measures.includes(FIRST_MEASURE) ? FIRST_MEASURE : measures[0]);
    fill("map-x", keyed, s.keys[0]);
    fill("map-y", [none, ...keyed], s.keys[1] ?? "");
    fill("map-facet", [none, ...keyed], "");
  }

  async drawMap() {
    if (!this.shown) return;
    setError($("map-error"), "");
    const q = new URLSearchParams({
      measure: $("map-measure").value,
      x: $("map-x").value,
      y: $("map-y").value,
    });
    if ($("map-facet").value) q.set("facet", $("map-facet").value);
    const img = $("sweep-map");
    try {
      const blob = await this.api().blob(`/api/sweeps/${this.shown}/map.png?${q}`);
      if (this.mapUrl) URL.revokeObjectURL(this.mapUrl);
      this.mapUrl = URL.createObjectURL(blob);
      img.src = this.mapUrl;
      img.alt = `map of ${q.get("measure")} over ${q.get("x")}${q.get("y") ? ` and ${q.get("y")}` : ""}`;
    } catch (err) {
      setError($("map-error"), err.text ?? err.message);
    }
  }

  async download() {
    if (!this.shown) return;
    try {
      await this.api().download(`/api/sweeps/${this.shown}/results.csv`, `sweep-${this.shown}.csv`);
    } catch (err) {
      setError($("map-error"), err.message);
    }
  }
}

const view = new SweepsView(() => window.hrnExperimenter.api);
window.hrnSweeps = view; // the Sweeps view's one object
view.start();
