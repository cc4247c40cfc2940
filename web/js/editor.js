// Renders and reads the scenario editor: one input per scenario field, grouped by table,
// and every validation problem the server reports shown at its field. The console's study
// editor (studies.js) is the same form with its own options.

/** Between two pages of a list of texts (the study's instructions). */
const PAGE_BREAK = "\n\n---\n\n";

/** Tables whose fields get inputs; `obstacles` and `driver` are edited as JSON. */
const JSON_FIELDS = new Set(["obstacles", "driver"]);

/**
 * The id of the input for a dotted field.
 * @param {string} prefix
 * @param {string} path
 */
function inputId(prefix, path) {
  return `${prefix}-${path.replace(/[^a-zA-Z0-9_]/g, "-")}`;
}

/**
 * A problem's field as the path of the input that shows it: `graph.edges[0]` is shown at
 * `graph.edges`, `obstacles[1].radius` at `obstacles`.
 * @param {string} field
 * @returns {string[]}  candidate paths, most specific first
 */
export function candidates(field) {
  const out = [];
  let path = "";
  for (const piece of field.split(".")) {
    const name = piece.replace(/\[.*$/, "");
    path = path ? `${path}.${name}` : name;
    out.push(path);
    if (name !== piece) break; // an index: nothing deeper has its own input
  }
  return out.reverse();
}

/** The scenario editor: a form built from a scenario document. */
export class ScenarioEditor {
  /**
   * @param {HTMLFormElement} form  its fields go into `form.querySelector(".fields")`
   * @param {{prefix?: string, jsonFields?: Iterable<string>, longFields?: Iterable<string>,
   *          extra?: string[], loose?: Iterable<string>, pages?: Iterable<string>,
   *          pretty?: boolean}} [options]
   *   the input ids' prefix; the fields edited as JSON in a text box; the long text fields;
   *   fields shown even when the document lacks them; fields read as JSON when they parse,
   *   else as text; lists of texts edited as pages separated by a line `---`; JSON boxes
   *   indented. The defaults are the scenario editor's.
   */
  constructor(form, options = {}) {
    this.prefix = options.prefix ?? "sc";
    this.jsonFields = new Set(options.jsonFields ?? JSON_FIELDS);
    this.longFields = new Set(options.longFields ?? ["description"]);
    this.extra = options.extra ?? ["driver"];
    this.loose = new Set(options.loose ?? []);
    this.pages = new Set(options.pages ?? []);
    this.pretty = options.pretty ?? false;
    this.form = form;
    this.box = form.querySelector(".fields");
    this.general = form.querySelector(".form-error");
    this.inputs = new Map(); // path -> {input, kind, error}
    this.groups = new Map(); // table -> {details, error}
  }

  /**
   * Build the inputs for a scenario.
   * @param {object} doc  the scenario as stored (fields left out take their default)
   * @param {object} resolved  the same with every default spelled out (for placeholders)
   * @param {boolean} readOnly  a shipped scenario: saving needs a new name
   */
  load(doc, resolved, readOnly) {
    this.box.replaceChildren();
    this.inputs.clear();
    this.groups.clear();
    this.clearProblems();
    const top = document.createElement("div");
    top.className = "group-top";
    this.box.append(top);
    for (const key of Object.keys(resolved)) {
      const value = doc[key];
      const shown = resolved[key];
      if (this.pages.has(key)) {
        top.append(this.field(key, key, value, shown, "pages"));
      } else if (this.jsonFields.has(key) || Array.isArray(shown)) {
        top.append(this.field(key, key, value, shown, "json"));
      } else if (shown !== null && typeof shown === "object") {
        const details = document.createElement("details");
        details.className = "group";
        const summary = document.createElement("summary");
        summary.textContent = `[${key}]`;
        const error = document.createElement("p");
        error.className = "field-error";
        error.id = `${inputId(this.prefix, key)}-error`;
        error.hidden = true;
        details.append(summary, error);
        for (const sub of Object.keys(shown)) {
          const path = `${key}.${sub}`;
          const kind = this.loose.has(path)
            ? "loose"
            : typeof shown[sub] === "boolean"
              ? "bool"
              : typeof shown[sub] === "string"
                ? "text"
                : "json";
          details.append(this.field(path, sub, value?.[sub], shown[sub], kind));
        }
        this.groups.set(key, { details, error });
        this.box.append(details);
      } else {
        const kind = typeof shown === "string" ? (this.longFields.has(key) ? "long" : "text") : "json";
        top.append(this.field(key, key, value, shown, kind));
      }
    }
    for (const key of this.extra) {
      if (!(key in resolved)) top.append(this.field(key, key, doc[key], null, "json"));
    }
    this.readOnly = readOnly;
  }

  /** One labelled input with its error line. */
  field(path, name, value, shown, kind) {
    const wrap = document.createElement("div");
    wrap.className = `field field-${kind}`;
    const id = inputId(this.prefix, path);
    const label = document.createElement("label");
    label.htmlFor = id;
    label.textContent = name;
    let input;
    if (kind === "bool") {
      input = document.createElement("input");
      input.type = "checkbox";
      input.checked = Boolean(value ?? shown);
    } else if (kind === "long" || kind === "pages" || (kind === "json" && this.jsonFields.has(path))) {
      input = document.createElement("textarea");
      input.rows = kind === "long" ? 2 : 3;
      if (this.pretty || kind === "pages") input.rows = kind === "long" ? 4 : 8;
    } else {
      input = document.createElement("input");
      input.type = "text";
    }
    if (kind !== "bool") {
      input.spellcheck = false;
      if (value === undefined || value === null) input.value = "";
      else if (kind === "pages") input.value = value.map((page) => String(page).trim()).join(PAGE_BREAK);
      else if (kind === "json" || (kind === "loose" && typeof value !== "string")) {
        input.value = this.pretty && input.tagName === "TEXTAREA" ? JSON.stringify(value, null, 2) : JSON.stringify(value);
      } else input.value = String(value);
      input.placeholder =
        kind === "pages"
          ? "Markdown; pages separated by a line ---"
          : shown === undefined || shown === null
          ? "none (default)"
          : kind === "json"
            ? JSON.stringify(shown)
            : String(shown);
    }
    input.id = id;
    input.name = path;
    const error = document.createElement("p");
    error.className = "field-error";
    error.id = `${id}-error`;
    error.hidden = true;
    input.setAttribute("aria-describedby", error.id);
    wrap.append(label, input, error);
    this.inputs.set(path, { input, kind, error, wrap });
    return wrap;
  }

  /**
   * The scenario document the inputs say; empty inputs are left out (their default).
   * @returns {object}
   * @throws {Error} with `problems` when an input cannot be read (shown at its field)
   */
  value() {
    const doc = {};
    const problems = [];
    for (const [path, { input, kind }] of this.inputs) {
      let v;
      if (kind === "bool") v = input.checked;
      else {
        const raw = input.value.trim();
        if (raw === "") continue;
        if (kind === "json") {
          try {
            v = JSON.parse(raw);
          } catch {
            problems.push({
              field: path,
              value: raw,
              message: "expected a number, true/false, or JSON such as [0.5, 1.0] or {\"kind\": \"box\", ...}",
            });
            continue;
          }
        } else if (kind === "pages") {
          v = raw.split(/^[ \t]*---[ \t]*$/m).map((page) => page.trim());
        } else if (kind === "loose") {
          try {
            v = JSON.parse(raw);
          } catch {
            v = raw; // plain text: a name
          }
        } else v = input.value;
      }
      const parts = path.split(".");
      if (parts.length === 1) doc[path] = v;
      else (doc[parts[0]] ??= {})[parts[1]] = v;
    }
    if (problems.length) {
      this.showProblems(problems);
      const err = new Error("some fields cannot be read");
      err.problems = problems;
      throw err;
    }
    return doc;
  }

  /** Remove every shown problem. */
  clearProblems() {
    for (const { input, error, wrap } of this.inputs.values()) {
      input.removeAttribute("aria-invalid");
      error.hidden = true;
      error.textContent = "";
      wrap.classList.remove("invalid");
    }
    for (const { error } of this.groups.values()) {
      error.hidden = true;
      error.textContent = "";
    }
    this.general.hidden = true;
    this.general.textContent = "";
  }

  /**
   * Show problems from the server (422 detail) or from `value`, each at its field; one
   * with no input of its own goes to its table, else under the form.
   * @param {{field: string, value: any, message: string}[]} problems
   */
  showProblems(problems) {
    this.clearProblems();
    let first = null;
    for (const p of problems) {
      const text = `${p.field}: ${p.message}` + (p.value !== undefined && p.value !== null ? ` (got ${JSON.stringify(p.value)})` : "");
      const path = candidates(p.field).find((c) => this.inputs.has(c));
      if (path) {
        const { input, error, wrap } = this.inputs.get(path);
        input.setAttribute("aria-invalid", "true");
        wrap.classList.add("invalid");
        error.hidden = false;
        error.textContent = error.textContent ? `${error.textContent}\n${text}` : text;
        const details = wrap.closest("details");
        if (details) details.open = true;
        first ??= input;
        continue;
      }
      const group = this.groups.get(p.field.split(".")[0]);
      const target = group ? group.error : this.general;
      if (group) group.details.open = true;
      target.hidden = false;
      target.textContent = target.textContent ? `${target.textContent}\n${text}` : text;
    }
    if (first) first.focus();
  }
}

/**
 * The document an editor's inputs say, or null when an input cannot be read (its problem
 * is shown at its field already); any other error is thrown. The console's scenario and
 * study editors both save and validate through it.
 * @param {ScenarioEditor} editor
 * @returns {object | null}
 */
export function readDocument(editor) {
  try {
    return editor.value();
  } catch (err) {
    if (err.problems) return null; // shown at the fields
    throw err;
  }
}
