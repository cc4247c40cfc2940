// The console's links panel: each edge's energy balance over its link (the passivity
// observer of both directions, what was emitted and given out, losses, controller actions),
// a red flag on an edge whose observed energy went negative (passivity broken), and the
// link controls, which go through the live parameters route (POST /api/trials/{id}/params).
// Fed by the `links` block of the experimenter's frames (server/protocol.py, Links).

import { ApiError } from "./api.js";

/** The controls: [dotted key, label, kind, hint]; kind "number" takes JSON (a list: per edge). */
export const CONTROLS = [
  ["channel.policy", "Policy", ["zero", "hold", "passive-hold"], "what a receiver gives without a fresh wave"],
  ["channel.loss", "Loss", "number", "probability, 0 ≤ loss < 1"],
  ["channel.loss_burst", "Burst", "number", "mean burst length (1: independent)"],
  ["channel.jitter", "Jitter [s]", "number", "std of a message's extra delay"],
  ["channel.delay_model", "Delay model", ["constant", "uniform", "steps", "random-walk", "trace"], ""],
  ["channel.delay_min", "Delay min [s]", "number", "uniform, random-walk"],
  ["channel.delay_max", "Delay max [s]", "number", "uniform, random-walk"],
  ["channel.delay_steps", "Steps", "number", "[[t, T], ...]"],
  ["channel.send_every", "Send every", "number", "a message every k ticks"],
  ["channel.scaling", "Scaling", "bool", "time-varying delay correction"],
  ["channel.tdpa", "TDPA", "bool", "passivity controller"],
  ["display.delay", "Display delay [s]", "number", "frames the participant sees"],
  ["display.loss", "Display loss", "number", "frames lost"],
  ["display.command_delay", "Command delay [s]", "number", "commands to the robots"],
  ["display.command_loss", "Command loss", "number", "commands lost"],
];

const el = (tag, props = {}, ...children) => {
  const e = Object.assign(document.createElement(tag), props);
  e.append(...children);
  return e;
};

/** An energy for the table: 4 decimals, or 3 significant digits when small. */
export function energy(v) {
  if (v === null || v === undefined || !Number.isFinite(v)) return "—";
  if (v !== 0 && Math.abs(v) < 1e-3) return v.toExponential(2);
  return v.toFixed(4);
}

/** A control's value as the API takes it, or throws naming the key. */
export function readControl(key, kind, input) {
  if (kind === "bool") return input.checked;
  if (Array.isArray(kind)) return input.value;
  const raw = input.value.trim();
  if (raw === "") return null;
  try {
    return JSON.parse(raw);
  } catch {
    throw new Error(`${key}: expected a number (or a JSON list, one per edge), got ${JSON.stringify(raw)}`);
  }
}

export class LinksPanel {
  /**
   * @param {HTMLElement} root  the panel's section (empty; the panel builds its content)
   * @param {(changes: object) => Promise<{applied: object[]}>} post  the params route
   */
  constructor(root, post) {
    this.root = root;
    this.post = post;
    this.names = []; // "i-j" per edge
    this.broken = []; // bool per edge, as the server judged it
    this.inputs = new Map(); // key -> [kind, input, error line]
    this.build();
  }

  build() {
    this.state = el("span", { className: "hint", id: "links-state" });
    this.alarm = el("p", { className: "links-alarm", id: "links-alarm", role: "alert", hidden: true });
    const head = el("tr");
    for (const [text, title] of [
      ["Edge", ""],
      ["Observer W", "energy sent to the direction minus given out (i←j / j←i); < 0: passivity broken"],
      ["Emitted", "energy the senders emitted (i←j / j←i)"],
      ["Given", "energy the receivers gave out (i←j / j←i)"],
      ["Lost", "messages lost (i←j / j←i)"],
      ["TDPA", "ticks the controller damped (i←j / j←i)"],
      ["", ""],
    ]) {
      head.append(el("th", { scope: "col", textContent: text, title }));
    }
    this.body = el("tbody");
    const table = el("table", { id: "links-table" }, el("thead", {}, head), this.body);
    this.form = el("form", { id: "links-form", className: "links-form", noValidate: true });
    for (const [key, label, kind, hint] of CONTROLS) {
      const id = `l-${key.replace(".", "-").replaceAll("_", "-")}`;
      let input;
      if (kind === "bool") input = el("input", { type: "checkbox", id });
      else if (Array.isArray(kind)) {
        input = el("select", { id });
        for (const v of kind) input.append(new Option(v, v));
      } else input = el("input", { type: "text", id, inputMode: "decimal", spellcheck: false });
      input.name = key;
      input.title = hint;
      const error = el("p", { className: "field-error", id: `${id}-error`, hidden: true });
      input.setAttribute("aria-describedby", error.id);
      input.addEventListener(kind === "bool" || Array.isArray(kind) ? "change" : "input", () => {
        input.dataset.dirty = "1";
      });
      const field = el("div", { className: `field${kind === "bool" ? " field-bool" : ""}` });
      field.append(el("label", { htmlFor: id, textContent: label }), input, error);
      this.form.append(field);
      this.inputs.set(key, [kind, input, error]);
    }
    this.apply = el("button", { type: "submit", id: "links-apply", textContent: "Apply" });
    this.said = el("p", { className: "field-error", id: "links-said", hidden: true });
    this.form.append(el("div", { className: "actions" }, this.apply), this.said);
    this.form.addEventListener("submit", (e) => {
      e.preventDefault();
      this.send();
    });
    this.root.append(
      el("div", { className: "panel-head" }, el("h2", { id: "h-links", textContent: "Links" }), this.state),
      this.alarm,
      el("div", { className: "table-wrap" }, table),
      el("details", { id: "links-controls" }, el("summary", { textContent: "Link parameters" }), this.form),
    );
  }

  /** A new trial (or none): forget the edges and every unsent edit. */
  clear() {
    this.names = [];
    this.broken = [];
    this.body.replaceChildren();
    this.state.textContent = "";
    this.alarm.hidden = true;
    for (const [, input, error] of this.inputs.values()) {
      delete input.dataset.dirty;
      this.setError(error, "");
    }
    this.setError(this.said, "");
  }

  /** The graph's edges (hello's `graph`, 1-based pairs). */
  setGraph(edges) {
    this.names = (edges ?? []).map(([i, j]) => `${i}-${j}`);
    if (this.body.rows.length !== this.names.length) this.update(null);
  }

  /** The selected trial's API view: the controls show its live parameters. */
  setTrial(view, live) {
    for (const [key, [kind, input]] of this.inputs) {
      input.disabled = !live;
      const v = view?.params?.[key];
      if (input.dataset.dirty || document.activeElement === input || v === undefined) continue;
      if (kind === "bool") input.checked = Boolean(v);
      else if (Array.isArray(kind)) input.value = v ?? kind[0];
      else input.value = v === null ? "" : JSON.stringify(v);
    }
    this.apply.disabled = !live;
  }

  /** A frame's `links` block (null: none yet). */
  update(links) {
    const e = this.names.length;
    if (this.body.rows.length !== e) {
      this.body.replaceChildren();
      for (const name of this.names) {
        const row = el("tr", {}, el("th", { scope: "row", textContent: name }));
        for (let c = 0; c < 6; c++) row.append(el("td"));
        row.dataset.edge = name;
        this.body.append(row);
      }
    }
    if (!links) return;
    this.broken = links.broken.slice();
    const pair = (a, f) => `${f(a[0])} / ${f(a[1])}`;
    for (let h = 0; h < e; h++) {
      const cells = this.body.rows[h].cells;
      const bad = Boolean(links.broken[h]);
      cells[1].textContent = pair(links.observer[h], energy);
      cells[2].textContent = pair(links.emitted[h], energy);
      cells[3].textContent = pair(links.given[h], energy);
      cells[4].textContent = pair(links.lost[h], String);
      cells[5].textContent = pair(links.actions[h], String);
      cells[6].textContent = bad ? "broken" : "";
      this.body.rows[h].classList.toggle("broken", bad);
    }
    this.state.textContent = links.active
      ? `link layer on · D = ${energy(links.dissipated)}`
      : "link layer off (constant delays)";
    const names = this.names.filter((_, h) => links.broken[h]);
    this.alarm.hidden = names.length === 0;
    this.alarm.textContent = names.length ? `Passivity broken on ${names.join(", ")}` : "";
  }

  setError(line, text, ok = false) {
    line.hidden = !text;
    line.textContent = text || "";
    line.classList.toggle("ok", ok);
  }

  /** Send every edited control in one change; refusals are shown at their fields. */
  async send() {
    const changes = {};
    for (const [key, [kind, input, error]] of this.inputs) {
      this.setError(error, "");
      input.removeAttribute("aria-invalid");
      if (!input.dataset.dirty) continue;
      try {
        changes[key] = readControl(key, kind, input);
      } catch (err) {
        this.setError(error, err.message);
        input.setAttribute("aria-invalid", "true");
        return;
      }
    }
    if (Object.keys(changes).length === 0) {
      this.setError(this.said, "nothing changed");
      return;
    }
    try {
      const got = await this.post(changes);
      for (const key of Object.keys(changes)) delete this.inputs.get(key)[1].dataset.dirty;
      const t = got.applied[0]?.t ?? 0;
      this.setError(this.said, `set at t = ${t.toFixed(2)} s: ${Object.keys(changes).join(", ")}`, true);
    } catch (err) {
      const problems = err instanceof ApiError ? err.problems : [];
      let shown = false;
      for (const p of problems) {
        const entry = this.inputs.get(p.field);
        if (!entry) continue;
        this.setError(entry[2], `${p.field}: ${p.message}`);
        entry[1].setAttribute("aria-invalid", "true");
        shown = true;
      }
      if (!shown) this.setError(this.said, err.message);
      else this.setError(this.said, "not applied: nothing changed");
    }
  }
}
