// The console's controls of the selected trial: start, pause, resume, stop and its own
// emergency stop; the emergency stop of every trial (the header's button, also Escape); and
// the live parameters (delay T, operator gain; POST /api/trials/{id}/params). A panel of the
// console's one app object (experimenter.js), which gives it the API, the selected trial,
// what to do with a trial's new view and how to re-read the trials list.

import { ApiError } from "./api.js";
import { $, setError } from "./dom.js";

export class ControlsPanel {
  /**
   * @param {object} hooks
   * @param {() => import("./api.js").Api} hooks.api the console's API (its token may change)
   * @param {() => string | null} hooks.selected the selected trial's id
   * @param {(id: string, view: object) => void} hooks.changed a trial's new view, from an action
   * @param {() => void} hooks.refresh re-read the trials list
   * @param {boolean} hooks.observer an observer's console: Escape stops nothing
   */
  constructor({ api, selected, changed, refresh, observer }) {
    this.api = api;
    this.selected = selected;
    this.changed = changed;
    this.refresh = refresh;
    this.observer = observer;
    this.estopTimer = null;
  }

  /** The controls' listeners: Escape, the buttons, the parameters' Set buttons. */
  wire() {
    window.addEventListener("keydown", (e) => {
      if (e.key === "Escape" && !this.observer) {
        e.preventDefault();
        this.estopAll();
      }
    });
    $("estop-all").addEventListener("click", () => this.estopAll());
    for (const action of ["start", "pause", "resume", "stop"]) {
      $(`act-${action}`).addEventListener("click", () => this.act(action));
    }
    $("act-estop").addEventListener("click", () => this.act("estop"));
    $("params").addEventListener("submit", (e) => {
      e.preventDefault();
      const key = e.submitter?.dataset.param;
      if (key) this.setParam(key);
    });
  }

  async act(action) {
    const id = this.selected();
    if (!id) return;
    setError($("trial-error"), "");
    try {
      const view = await this.api().post(`/api/trials/${id}/${action}`);
      this.changed(id, view);
    } catch (err) {
      setError($("trial-error"), err.message);
    }
    this.refresh();
  }

  async estopAll() {
    const button = $("estop-all");
    button.classList.add("pressed");
    setTimeout(() => button.classList.remove("pressed"), 600);
    const said = $("estop-status");
    try {
      const got = await this.api().post("/api/estop");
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
    this.refresh();
  }

  async setParam(key) {
    const id = this.selected();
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
      const got = await this.api().post(`/api/trials/${id}/params`, { [key]: value });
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
}
