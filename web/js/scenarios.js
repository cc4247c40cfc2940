// The console's scenarios: the list of shipped and saved scenarios (and the trial form's
// choice of the valid ones), and the editor that opens, validates and saves one.

import { ApiError } from "./api.js";
import { ScenarioEditor, readDocument } from "./editor.js";
import { $ } from "./dom.js";

/** The scenario list and its editor (the #scenario-list, #tf-scenario and #editor elements). */
export class ScenarioPanel {
  /**
   * @param {() => import("./api.js").Api} api the console's current API client
   * @param {(text: string, bad: boolean) => void} onStatus the console's status line
   */
  constructor(api, onStatus) {
    this.api = api;
    this.onStatus = onStatus;
    this.editor = new ScenarioEditor($("editor"));
    this.scenarios = [];
    this.editing = null; // { name, readOnly } of the scenario in the editor
    $("editor").addEventListener("submit", (e) => {
      e.preventDefault();
      this.save();
    });
    $("editor-validate").addEventListener("click", () => this.validate());
    $("editor-close").addEventListener("click", () => {
      $("editor").hidden = true;
    });
  }

  async load() {
    this.scenarios = await this.api().get("/api/scenarios");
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
      button.addEventListener("click", () => this.open(s.name));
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

  async open(name) {
    const form = $("editor");
    try {
      const got = await this.api().get(`/api/scenarios/${encodeURIComponent(name)}`);
      const resolved = (await this.api().post("/api/scenarios/validate", got.scenario)).scenario;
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
      this.onStatus(`cannot open ${name}: ${err.message}`, true);
    }
  }

  async validate() {
    const doc = readDocument(this.editor);
    if (!doc) return;
    this.editor.clearProblems();
    try {
      await this.api().post("/api/scenarios/validate", doc);
      $("editor-status").textContent = "Valid.";
    } catch (err) {
      this.failed(err);
    }
  }

  async save() {
    const doc = readDocument(this.editor);
    if (!doc) return;
    this.editor.clearProblems();
    const name = doc.name ?? this.editing?.name;
    if (!name) {
      this.editor.showProblems([{ field: "name", value: null, message: "a scenario needs a name" }]);
      return;
    }
    try {
      await this.api().put(`/api/scenarios/${encodeURIComponent(name)}`, doc);
      $("editor-status").textContent = `Saved as ${name}.`;
      await this.load();
      this.editing = { name, readOnly: false };
    } catch (err) {
      if (err instanceof ApiError && err.status === 403) {
        this.editor.showProblems([{ field: "name", value: name, message: err.text }]);
        return;
      }
      this.failed(err);
    }
  }

  failed(err) {
    $("editor-status").textContent = "";
    if (err instanceof ApiError && err.problems.length) this.editor.showProblems(err.problems);
    else this.editor.showProblems([{ field: "", value: null, message: err.message }]);
  }
}
