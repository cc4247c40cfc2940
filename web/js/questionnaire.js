// A questionnaire step's form, from the items the server sends (server/questionnaires.py
// items_of): NASA-TLX sliders with their official definitions (0-100 in steps of 5, no
// position until the participant sets one), likert items as radio groups, text items as
// text boxes, and the TLX pairwise comparisons as two-button choices. `value()` reads the
// answers (or names every item left unanswered); `showProblems` puts the server's 422
// problems at their items.

/** The TLX subscales' titles, for a pair whose options come without labels. */
export const TLX_TITLES = {
  mental: "Mental Demand",
  physical: "Physical Demand",
  temporal: "Temporal Demand",
  performance: "Performance",
  effort: "Effort",
  frustration: "Frustration",
};

let serial = 0; // ids unique within the page (a form per step, one at a time)

function make(tag, props = {}, ...children) {
  const el = document.createElement(tag);
  for (const [k, v] of Object.entries(props)) {
    if (k === "class") el.className = v;
    else if (k === "text") el.textContent = v;
    else if (k in el) el[k] = v;
    else el.setAttribute(k, v);
  }
  el.append(...children);
  return el;
}

/** The form of one questionnaire step. */
export class QuestionnaireForm {
  /** @param {object[]} items  the step's items ({name, kind, label, ...}) */
  constructor(items) {
    this.items = items;
    this.fields = new Map(); // name -> {item, box, error, read: () => value|undefined}
    this.prefix = `q${++serial}`;
    this.element = make("div", { class: "questionnaire" });
    for (const item of items) this.element.append(this.render(item));
  }

  render(item) {
    const id = `${this.prefix}-${item.name.replace(/[^a-zA-Z0-9_-]/g, "-")}`;
    const error = make("p", { class: "item-error", id: `${id}-error`, role: "alert", hidden: true });
    const box = make("fieldset", { class: `q-item q-${item.kind}` });
    box.dataset.item = item.name;
    let read;
    switch (item.kind) {
      case "tlx":
        read = this.slider(item, id, box, error);
        break;
      case "likert":
        read = this.likert(item, id, box, error);
        break;
      case "text":
        read = this.text(item, id, box, error);
        break;
      case "pair":
        read = this.pair(item, id, box, error);
        break;
      default:
        throw new Error(`questionnaire item ${item.name}: unknown kind ${JSON.stringify(item.kind)}`);
    }
    box.append(error);
    this.fields.set(item.name, { item, box, error, read });
    return box;
  }

  /** A NASA-TLX scale: a slider without a thumb until it is set, its value shown. */
  slider(item, id, box, error) {
    const min = item.min ?? 0;
    const max = item.max ?? 100;
    const step = item.step ?? 5;
    const [low, high] = item.anchors ?? ["Very Low", "Very High"];
    box.append(make("legend", { text: item.label ?? TLX_TITLES[item.name] ?? item.name }));
    if (item.question) box.append(make("p", { class: "question", id: `${id}-question`, text: item.question }));
    if (item.definition) box.append(make("p", { class: "definition", id: `${id}-def`, text: item.definition }));
    const input = make("input", { type: "range", id, min, max, step, value: String((min + max) / 2) });
    input.classList.add("untouched");
    input.setAttribute(
      "aria-describedby",
      [item.question ? `${id}-question` : "", item.definition ? `${id}-def` : "", `${id}-error`].join(" ").trim(),
    );
    input.setAttribute("aria-valuetext", "not answered");
    input.setAttribute("aria-label", `${item.label ?? item.name}: ${low} (${min}) to ${high} (${max})`);
    const shown = make("output", { class: "value unset", htmlFor: id, text: "not set" });
    const set = () => {
      input.classList.remove("untouched");
      shown.classList.remove("unset");
      shown.textContent = input.value;
      input.setAttribute("aria-valuetext", input.value);
      this.clearOne(item.name);
    };
    input.addEventListener("input", set);
    input.addEventListener("change", set);
    input.addEventListener("click", set); // a click where the hidden thumb already is
    const scale = make("div", { class: "scale" }, input);
    const anchors = make(
      "div",
      { class: "anchors", "aria-hidden": "true" },
      make("span", { text: low }),
      make("span", { text: high }),
    );
    box.append(make("div", { class: "slider-row" }, make("div", { class: "slider" }, scale, anchors), shown));
    return () => (input.classList.contains("untouched") ? undefined : Number(input.value));
  }

  /** A likert item: `points` radio buttons, numbered from 1. */
  likert(item, id, box, error) {
    box.append(make("legend", { text: item.label ?? item.name }));
    const points = item.points ?? 7;
    const row = make("div", { class: "likert", role: "radiogroup" });
    const inputs = [];
    for (let v = 1; v <= points; v++) {
      const input = make("input", { type: "radio", name: id, id: `${id}-${v}`, value: String(v) });
      input.addEventListener("change", () => this.clearOne(item.name));
      inputs.push(input);
      row.append(make("label", { class: "point", htmlFor: `${id}-${v}` }, input, make("span", { text: String(v) })));
    }
    box.append(row);
    if (item.anchors) {
      box.append(
        make("div", { class: "anchors" }, make("span", { text: item.anchors[0] }), make("span", { text: item.anchors[1] })),
      );
    }
    return () => {
      const on = inputs.find((i) => i.checked);
      return on ? Number(on.value) : undefined;
    };
  }

  /** A free-text item (an empty answer is an answer). */
  text(item, id, box, error) {
    const label = make("label", { htmlFor: id, text: item.label ?? item.name });
    box.append(make("legend", { class: "visually-hidden", text: item.label ?? item.name }), label);
    const area = make("textarea", { id, rows: 3 });
    area.setAttribute("aria-describedby", `${id}-error`);
    area.addEventListener("input", () => this.clearOne(item.name));
    box.append(area);
    return () => area.value;
  }

  /** A pairwise comparison: two buttons, one pressed. */
  pair(item, id, box, error) {
    box.append(make("legend", { text: item.label ?? "Which contributed more to your workload?" }));
    const row = make("div", { class: "pair", role: "radiogroup" });
    let chosen;
    const buttons = (item.options ?? []).map((option, i) => {
      const title = item.option_labels?.[i] ?? TLX_TITLES[option] ?? option;
      const b = make("button", { type: "button", class: "choice", text: title });
      b.dataset.option = option;
      b.setAttribute("role", "radio");
      b.setAttribute("aria-checked", "false");
      b.addEventListener("click", () => {
        chosen = option;
        for (const other of buttons) other.setAttribute("aria-checked", String(other === b));
        this.clearOne(item.name);
      });
      return b;
    });
    row.append(...buttons);
    box.append(row);
    return () => chosen;
  }

  /**
   * The answers, by item name.
   * @throws {Error} with `problems` naming every item left unanswered (shown at each)
   */
  value() {
    const answers = {};
    const problems = [];
    for (const [name, { item, read }] of this.fields) {
      const v = read();
      if (v === undefined) {
        const what = item.kind === "tlx" ? "set this scale (click on it)" : item.kind === "pair" ? "choose one of the two" : "choose one";
        problems.push({ field: name, value: null, message: `not answered: ${what}` });
      } else answers[name] = v;
    }
    if (problems.length) {
      this.showProblems(problems);
      const err = new Error(`${problems.length} question(s) not answered`);
      err.problems = problems;
      throw err;
    }
    return answers;
  }

  clearOne(name) {
    const f = this.fields.get(name);
    if (!f) return;
    f.error.hidden = true;
    f.error.textContent = "";
    f.box.classList.remove("invalid");
  }

  /**
   * Show problems at their items; a problem whose field names no item is returned.
   * @param {{field: string, value?: any, message: string}[]} problems
   * @returns {string[]}  the texts of problems without an item
   */
  showProblems(problems) {
    for (const name of this.fields.keys()) this.clearOne(name);
    const rest = [];
    let first = null;
    for (const p of problems) {
      const name = this.itemOf(p);
      const f = name && this.fields.get(name);
      if (!f) {
        rest.push(p.field ? `${p.field}: ${p.message}` : p.message);
        continue;
      }
      f.error.hidden = false;
      f.error.textContent = f.error.textContent ? `${f.error.textContent}\n${p.message}` : p.message;
      f.box.classList.add("invalid");
      first ??= f.box;
    }
    if (first) {
      first.scrollIntoView({ block: "center" });
      first.querySelector("input, textarea, button")?.focus({ preventScroll: true });
    }
    return rest;
  }

  /** The item a problem is about: its field (`mental`, `answers.mental`) or its message. */
  itemOf(p) {
    const parts = String(p.field ?? "").split(".");
    for (const part of parts.reverse()) if (this.fields.has(part)) return part;
    const m = /^(?:tlx|likert|text|pair)?:?\s*([\w-]+):/.exec(String(p.message ?? ""));
    return m && this.fields.has(m[1]) ? m[1] : null;
  }
}
