// The console's Studies view: the studies (shipped and yours) and their editor (errors at the
// field, as the scenario editor: editor.js), enrolling a participant (a copyable session
// link), the study's sessions with their step and state (polled every 2 s), abandoning one,
// starting a session's waiting trial, and the study's trials.csv, dataset.zip and report.
// Its own module beside experimenter.js; it borrows that page's REST client (the token).

import { ApiError } from "./api.js";
import { ScenarioEditor, readDocument } from "./editor.js";
import { $, setError } from "./dom.js";

/** How often the sessions of the selected study are refreshed (ms). */
const SESSIONS_POLL = 2000;

/** Every field of a study with its default (the editor's placeholders), as server/study.py. */
const STUDY_DEFAULTS = {
  name: "",
  title: "",
  description: "",
  consent: "",
  instructions: [],
  conditions: [],
  design: { order: "fixed", repetitions: 1, practice: null, seed: 0, assignment: "balanced", stale_after: 3600 },
  questionnaires: [],
};

/** What "New study" starts from. */
const NEW_STUDY = {
  name: "my-study",
  title: "My study",
  consent: "You will steer a group of simulated robots with the mouse.",
  instructions: ["Press and drag to move the blue dot onto the red one."],
  conditions: [
    { name: "no-delay", scenario: "paper-no-delay" },
    { name: "delay", scenario: "paper-delay" },
  ],
  design: { order: "latin-square", practice: "no-delay", seed: 1 },
  questionnaires: [{ after: "trial", nasa_tlx: true }],
};

const DOWNLOADS = [
  ["trials.csv", "trials.csv"],
  ["dataset.zip", "dataset.zip"],
  ["report", "report.html"],
];

function ago(t) {
  if (!t) return "—";
  const s = Math.max(0, Date.now() / 1000 - t);
  if (s < 60) return `${Math.round(s)} s ago`;
  if (s < 3600) return `${Math.round(s / 60)} min ago`;
  return `${(s / 3600).toFixed(1)} h ago`;
}

/** The Studies view of the console. */
export class StudiesView {
  /** @param {() => import("./api.js").Api} api  the console's REST client, when asked */
  constructor(api) {
    this.api = api;
    this.editor = new ScenarioEditor($("study-editor"), {
      prefix: "st",
      jsonFields: ["conditions", "questionnaires"],
      pages: ["instructions"],
      longFields: ["description", "consent"],
      extra: [],
      loose: ["design.practice"],
      pretty: true,
    });
    this.studies = [];
    this.selected = null; // study name
    this.editing = null; // {name, readOnly}
    this.poll = null;
    this.rows = new Map(); // session id -> row
  }

  start() {
    $("tab-trials").addEventListener("click", () => this.show(false));
    $("tab-studies").addEventListener("click", () => this.show(true));
    $("study-new").addEventListener("click", () => this.openEditor(null));
    $("study-editor").addEventListener("submit", (e) => {
      e.preventDefault();
      this.save();
    });
    $("study-validate").addEventListener("click", () => this.validate());
    $("study-close").addEventListener("click", () => {
      $("study-editor").hidden = true;
    });
    $("study-delete").addEventListener("click", () => this.remove());
    $("enrol-form").addEventListener("submit", (e) => {
      e.preventDefault();
      this.enrol();
    });
    $("enrol-copy").addEventListener("click", () => this.copy());
    $("session-filter").addEventListener("change", () => this.refreshSessions());
    for (const [path, filename] of DOWNLOADS) {
      const b = document.createElement("button");
      b.type = "button";
      b.className = "small";
      b.textContent = filename;
      b.dataset.download = path;
      b.addEventListener("click", () => this.download(path, filename));
      $("study-downloads").append(b);
    }
    window.addEventListener("hashchange", () => this.show(location.hash === "#studies", false));
    if (location.hash === "#studies") this.show(true, false);
  }

  /** Switch the console between its Trials and Studies views. */
  show(studies, setHash = true) {
    $("trials-view").hidden = studies;
    $("studies-view").hidden = !studies;
    $("tab-trials").setAttribute("aria-selected", String(!studies));
    $("tab-studies").setAttribute("aria-selected", String(studies));
    if (setHash) history.replaceState(null, "", `${location.pathname}${location.search}${studies ? "#studies" : ""}`);
    clearInterval(this.poll);
    this.poll = null;
    if (!studies) return;
    this.loadStudies();
    this.poll = setInterval(() => this.refreshSessions(), SESSIONS_POLL);
  }

  // -- the studies ---------------------------------------------------------------------------

  async loadStudies() {
    try {
      this.studies = await this.api().get("/api/studies");
      setError($("studies-error"), "");
    } catch (err) {
      setError($("studies-error"), `cannot list studies: ${err.message}`);
      return;
    }
    const list = $("study-list");
    list.replaceChildren();
    for (const s of this.studies) {
      const li = document.createElement("li");
      li.dataset.study = s.name;
      li.classList.toggle("selected", s.name === this.selected);
      const button = document.createElement("button");
      button.type = "button";
      button.className = "link";
      button.textContent = s.name;
      button.addEventListener("click", () => this.select(s.name));
      const tags = document.createElement("span");
      tags.className = "tags";
      tags.textContent = s.read_only ? "shipped" : "yours";
      const desc = document.createElement("span");
      desc.className = "hint";
      const conditions = (s.conditions ?? []).map((c) => (typeof c === "string" ? c : c.name));
      desc.textContent = [s.title, conditions.length ? `conditions: ${conditions.join(", ")}` : ""].filter(Boolean).join(" · ");
      li.append(button, tags, desc);
      list.append(li);
    }
    if (!this.selected && this.studies.length) this.select(this.studies[0].name);
  }

  /** Make a study the one whose sessions, enrolment and downloads are shown. */
  async select(name) {
    this.selected = name;
    for (const li of $("study-list").children) li.classList.toggle("selected", li.dataset.study === name);
    $("study-name").textContent = name;
    $("study-panel").hidden = false;
    $("enrol-link").hidden = true;
    setError($("enrol-error"), "");
    $("session-rows").replaceChildren();
    this.rows.clear();
    const s = this.studies.find((x) => x.name === name);
    $("study-title").textContent = s?.title ?? "";
    this.openEditor(name);
    await this.refreshSessions();
  }

  async openEditor(name) {
    let doc = NEW_STUDY;
    let readOnly = false;
    if (name) {
      try {
        const got = await this.api().get(`/api/studies/${encodeURIComponent(name)}`);
        doc = got.study ?? got;
        readOnly = Boolean(got.read_only);
      } catch (err) {
        setError($("studies-error"), `cannot open ${name}: ${err.message}`);
        return;
      }
    }
    const resolved = { ...STUDY_DEFAULTS, ...doc, design: { ...STUDY_DEFAULTS.design, ...(doc.design ?? {}) } };
    this.editor.load(doc, resolved, readOnly);
    this.editing = { name, readOnly };
    $("study-editor-title").textContent = name ? `Edit ${name}` : "New study";
    $("study-editor-note").textContent = readOnly
      ? "Shipped and read-only: change its name to save a copy."
      : "Empty fields take their default (shown greyed). Instructions: pages separated by a line ---; conditions and questionnaires are JSON.";
    $("study-editor-status").textContent = "";
    $("study-delete").hidden = !name || readOnly;
    $("study-editor").hidden = false;
  }

  async validate() {
    const doc = readDocument(this.editor);
    if (!doc) return;
    this.editor.clearProblems();
    try {
      const got = await this.api().post("/api/studies/validate", doc);
      if (got && got.valid === false && got.problems?.length) {
        this.editor.showProblems(got.problems);
        $("study-editor-status").textContent = "";
        return;
      }
      $("study-editor-status").textContent = "Valid.";
    } catch (err) {
      this.editorFailed(err);
    }
  }

  async save() {
    const doc = readDocument(this.editor);
    if (!doc) return;
    this.editor.clearProblems();
    const name = doc.name;
    if (!name) {
      this.editor.showProblems([{ field: "name", value: null, message: "a study needs a name" }]);
      return;
    }
    const known = this.studies.some((s) => s.name === name);
    try {
      if (known) await this.api().put(`/api/studies/${encodeURIComponent(name)}`, doc);
      else await this.api().post("/api/studies", doc);
      $("study-editor-status").textContent = `Saved as ${name}.`;
      await this.loadStudies();
      await this.select(name);
      $("study-editor-status").textContent = `Saved as ${name}.`;
    } catch (err) {
      if (err instanceof ApiError && (err.status === 403 || err.status === 409)) {
        this.editor.showProblems([{ field: "name", value: name, message: err.text }]);
        return;
      }
      this.editorFailed(err);
    }
  }

  async remove() {
    const name = this.editing?.name;
    if (!name || !confirm(`Delete the study ${name}? Its sessions and trials stay recorded.`)) return;
    try {
      await this.api().request("DELETE", `/api/studies/${encodeURIComponent(name)}`);
      this.selected = null;
      $("study-editor").hidden = true;
      $("study-panel").hidden = true;
      await this.loadStudies();
    } catch (err) {
      this.editorFailed(err);
    }
  }

  editorFailed(err) {
    $("study-editor-status").textContent = "";
    if (err instanceof ApiError && err.problems.length) this.editor.showProblems(err.problems);
    else this.editor.showProblems([{ field: "", value: null, message: err.message }]);
  }

  // -- enrolling -----------------------------------------------------------------------------

  async enrol() {
    const input = $("enrol-participant");
    const participant = input.value.trim();
    setError($("enrol-error"), "");
    input.removeAttribute("aria-invalid");
    if (!participant) {
      setError($("enrol-error"), "participant: expected an id such as p01, got nothing");
      input.setAttribute("aria-invalid", "true");
      return;
    }
    $("enrol-submit").disabled = true;
    try {
      const got = await this.api().post(`/api/studies/${encodeURIComponent(this.selected)}/sessions`, { participant });
      $("enrol-url").value = got.session_url;
      $("enrol-open").href = got.session_url;
      $("enrol-order").textContent = `${got.participant}: ${got.order.join(" → ")}${got.row === null || got.row === undefined ? "" : ` (order row ${got.row + 1})`}`;
      $("enrol-copied").textContent = "";
      $("enrol-link").hidden = false;
      input.value = "";
      await this.refreshSessions();
    } catch (err) {
      const p = err instanceof ApiError ? err.problems[0] : null;
      setError($("enrol-error"), p ? `${p.field}: ${p.message}` : err instanceof ApiError ? err.text : err.message);
      input.setAttribute("aria-invalid", "true");
    } finally {
      $("enrol-submit").disabled = false;
    }
  }

  async copy() {
    const input = $("enrol-url");
    try {
      await navigator.clipboard.writeText(input.value);
      $("enrol-copied").textContent = "Copied.";
    } catch {
      input.select();
      const ok = document.execCommand("copy");
      $("enrol-copied").textContent = ok ? "Copied." : "Select the link and copy it (Ctrl+C).";
    }
  }

  // -- sessions ------------------------------------------------------------------------------

  async refreshSessions() {
    const study = this.selected;
    if (!study || $("studies-view").hidden) return;
    const state = $("session-filter").value;
    const query = new URLSearchParams({ study });
    if (state) query.set("state", state);
    let list;
    try {
      list = await this.api().get(`/api/sessions?${query}`);
      setError($("sessions-error"), "");
    } catch (err) {
      setError($("sessions-error"), `cannot list sessions: ${err.message}`);
      return;
    }
    if (study !== this.selected) return;
    const body = $("session-rows");
    const seen = new Set();
    for (const s of list) {
      seen.add(s.id);
      let row = this.rows.get(s.id);
      if (!row) {
        row = this.makeRow(s);
        this.rows.set(s.id, row);
      }
      body.append(row); // in the server's order
      this.fillRow(row, s);
    }
    for (const [id, row] of this.rows) {
      if (!seen.has(id)) {
        row.remove();
        this.rows.delete(id);
      }
    }
    $("sessions-empty").hidden = list.length > 0;
    if (!state) this.showRows(list);
  }

  /** How many sessions each order row has among those that count (finished or active). */
  showRows(list) {
    const used = new Map();
    for (const s of list) {
      if (s.row === null || s.row === undefined) continue;
      if (s.state !== "finished" && s.state !== "active") continue;
      const key = `${s.row + 1}: ${(s.order ?? []).join(" → ")}`;
      used.set(key, (used.get(key) ?? 0) + 1);
    }
    const parts = [...used].sort().map(([key, n]) => `row ${key}: ${n} session${n === 1 ? "" : "s"}`);
    $("session-balance").textContent = parts.length
      ? `Order rows among finished and active sessions: ${parts.join("; ")}`
      : "";
  }

  makeRow(s) {
    const row = document.createElement("tr");
    row.dataset.session = s.id;
    for (let i = 0; i < 7; i++) row.append(document.createElement("td"));
    const start = document.createElement("button");
    start.type = "button";
    start.className = "small";
    start.textContent = "Start trial";
    start.title = "Start the trial waiting for the participant's \"I'm ready\"";
    start.dataset.action = "start";
    start.hidden = true;
    start.addEventListener("click", () => this.startTrial(row));
    row.cells[6].append(start, " ");
    const abandon = document.createElement("button");
    abandon.type = "button";
    abandon.className = "small";
    abandon.textContent = "Abandon";
    abandon.dataset.action = "abandon";
    abandon.addEventListener("click", () => this.abandon(s.id, s.participant));
    row.cells[6].append(abandon);
    return row;
  }

  fillRow(row, s) {
    const c = row.cells;
    c[0].textContent = String(s.number ?? "");
    c[1].textContent = s.participant + (s.scripted ? " (scripted)" : "");
    c[2].textContent = (s.order ?? []).join(" → ");
    c[3].textContent = s.state;
    c[3].dataset.state = s.state;
    const p = s.progress;
    const where = s.state === "active" ? `${s.current}: ${s.current_kind ?? "?"}` : s.current_kind ?? "";
    const onTrial = s.state === "active" && (s.current_kind === "trial" || s.current_kind === "practice");
    // on a trial step, keep the trial's state shown until the next answer about it
    const cached = onTrial && row.stepText?.where === where ? row.stepText.text : null;
    c[4].textContent = cached ?? (p && p.trials ? `${where} · trial ${p.trial}/${p.trials}` : where);
    c[5].textContent = ago(s.updated);
    c[5].title = s.updated ? new Date(s.updated * 1000).toISOString() : "";
    row.querySelector('[data-action="abandon"]').disabled = s.state !== "active";
    if (onTrial) this.trialOf(row, s, where);
    else {
      row.querySelector('[data-action="start"]').hidden = true;
      delete row.dataset.trial;
    }
  }

  /** A session on a trial step: its trial's state in the row, and "Start trial" while it waits. */
  async trialOf(row, s, where) {
    let step;
    try {
      const view = await this.api().get(`/api/sessions/${encodeURIComponent(s.id)}`);
      step = view.current;
    } catch {
      return; // the next poll tries again
    }
    if (!step || !step.trial) return;
    row.dataset.trial = step.trial;
    const state = step.state === "interrupted" ? "interrupted" : step.trial_state ?? "";
    const p = s.progress;
    const text = `${where}${state ? ` (${state})` : ""}${p && p.trials ? ` · trial ${p.trial}/${p.trials}` : ""}`;
    row.stepText = { where, text };
    row.cells[4].textContent = text;
    row.querySelector('[data-action="start"]').hidden = state !== "created";
  }

  async startTrial(row) {
    const trial = row.dataset.trial;
    if (!trial) return;
    setError($("sessions-error"), "");
    try {
      await this.api().post(`/api/trials/${encodeURIComponent(trial)}/start`);
    } catch (err) {
      setError($("sessions-error"), err.message);
    }
    await this.refreshSessions();
  }

  async abandon(id, participant) {
    if (!confirm(`Abandon the session of ${participant}? A running trial of it is stopped.`)) return;
    try {
      await this.api().post(`/api/sessions/${encodeURIComponent(id)}/abandon`);
    } catch (err) {
      setError($("sessions-error"), err.message);
    }
    await this.refreshSessions();
  }

  async download(path, filename) {
    setError($("downloads-error"), "");
    const said = $("downloads-status");
    said.textContent = `Preparing ${filename}…`;
    try {
      await this.api().download(`/api/studies/${encodeURIComponent(this.selected)}/${path}`, `${this.selected}-${filename}`);
      said.textContent = `Downloaded ${this.selected}-${filename}.`;
    } catch (err) {
      said.textContent = "";
      setError($("downloads-error"), err.message);
    }
  }
}

const view = new StudiesView(() => window.hrnExperimenter.api);
window.hrnStudies = view; // the Studies view's one object
view.start();
