// The console's trial form: a scenario, the participant and condition, overrides and an
// operator model; creating the trial shows the participant's link to copy.

import { ApiError } from "./api.js";
import { $, setError } from "./dom.js";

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

/** The #trial-form and its participant link (#tf-link). */
export class TrialForm {
  /**
   * @param {() => import("./api.js").Api} api the console's current API client
   * @param {(trial: object) => Promise<void>} onCreated called with the API's view of a new trial
   */
  constructor(api, onCreated) {
    this.api = api;
    this.onCreated = onCreated;
    $("trial-form").addEventListener("submit", (e) => {
      e.preventDefault();
      this.create();
    });
    $("tf-copy").addEventListener("click", () => this.copyLink());
  }

  async create() {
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
      const trial = await this.api().post("/api/trials", body);
      $("tf-url").value = trial.participant_url;
      $("tf-open").href = trial.participant_url;
      $("tf-copied").textContent = "";
      $("tf-link").hidden = false;
      await this.onCreated(trial);
    } catch (err) {
      this.failed(err, overrides);
    } finally {
      $("tf-create").disabled = false;
    }
  }

  failed(err, overrides) {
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
}
