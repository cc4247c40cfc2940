// The console's results of the selected trial: its metrics, its downloads (samples,
// summary, figures, a comparison) and the figures, drawn once the trial has ended.

import { $, setError } from "./dom.js";

export const FIGURES = [
  ["trajectories", "Trajectories of q_i and z"],
  ["positions", "x(t) and y(t)"],
  ["input", "Human input u_h(t)"],
  ["energy", "Energy balance"],
];
export const LIVE_STATES = new Set(["created", "running", "paused"]);

/** A metric for a table cell: an em dash when absent, integers as they are. */
export function fmt(v, digits = 1) {
  if (v === null || v === undefined) return "—";
  if (typeof v === "number") return Number.isInteger(v) ? String(v) : v.toFixed(digits);
  return String(v);
}

/** The #results box: #metrics, #downloads, #figures, against #compare-with. */
export class ResultsPanel {
  /**
   * @param {() => import("./api.js").Api} api the console's current API client
   * @param {() => string | null} selected the id of the trial the console shows
   */
  constructor(api, selected) {
    this.api = api;
    this.selected = selected;
    this.figureUrls = [];
    this.figuresFor = null; // "id:state:compare" the figures shown were drawn for
  }

  /** Draw again on the next show, even if nothing changed (another trial was selected). */
  forget() {
    this.figuresFor = null;
  }

  show(view, liveMetrics, force) {
    $("results-id").textContent = view.id;
    const m = (LIVE_STATES.has(view.state) ? liveMetrics : null) ?? view.metrics ?? {};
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
    this.downloads(view);
    const other = $("compare-with").value;
    const key = `${view.id}:${view.state}:${other}`;
    const drawable = view.ticks > 0 && !LIVE_STATES.has(view.state);
    if (!drawable) {
      if (this.figuresFor !== key) this.clear(view.ticks > 0 ? "Figures are drawn when the trial ends." : "No samples yet.");
      this.figuresFor = key;
      return;
    }
    if (!force && this.figuresFor === key) return;
    this.figuresFor = key;
    this.figures(view, other);
  }

  downloads(view) {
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
          await this.api().download(path, filename);
        } catch (err) {
          setError($("results-error"), err.message);
        }
      });
      box.append(b);
    }
  }

  clear(text) {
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

  async figures(view, other) {
    this.clear("Drawing figures…");
    setError($("results-error"), "");
    const wanted = other
      ? [[`/api/trials/${view.id}/compare/${other}.png`, `${view.id} compared with ${other}`, "compare"]]
      : [];
    for (const [name, title] of FIGURES) wanted.push([`/api/trials/${view.id}/figures/${name}.png`, title, name]);
    const images = [];
    try {
      for (const [path, title, name] of wanted) {
        const url = URL.createObjectURL(await this.api().blob(path));
        images.push([url, title, name]);
      }
    } catch (err) {
      for (const [url] of images) URL.revokeObjectURL(url);
      this.clear("");
      setError($("results-error"), `cannot draw the figures: ${err.message}`);
      return;
    }
    if (this.selected() !== view.id) {
      for (const [url] of images) URL.revokeObjectURL(url);
      return;
    }
    this.clear("");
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
