// The server's load in the experimenter console: how many trials hold a place (running,
// paused or starting), the limit and where it came from (GET /api/load, server/capacity.py),
// shown in the top bar; from the server's `warn_at` on (WARN_SHARE of the limit) a warning
// under the trial controls says how many places are left, and at the limit that a start is
// refused (503) until a trial ends. The level is the server's (`ok`, `high`, `full`): the
// rule lives in one place.

const SOURCE = { "--max-trials": "--max-trials", measured: "measured at start-up" };

/**
 * What the console says of a load.
 * @param {{running: number, limit: number, source: string, level: string, warn_at: number,
 *          workers: number, states: {running: number, paused: number, starting: number}}} load
 * @returns {{badge: string, title: string, warning: string}}  warning: "" when none
 */
export function describeLoad(load) {
  const { running, limit, level } = load;
  const source = SOURCE[load.source] ?? load.source;
  const s = load.states;
  const workers = load.workers === 0 ? "in-process" : `${load.workers} worker processes`;
  const title =
    `${s.running} running, ${s.paused} paused, ${s.starting} starting; the limit is ` +
    `${limit} (${source}); ${workers}`;
  let warning = "";
  if (level === "full") {
    warning =
      `At capacity: ${running} of ${limit} trials are running or paused. Starting another ` +
      "is refused (503) until one ends.";
  } else if (level === "high") {
    const left = limit - running;
    warning =
      `High load: ${running} of ${limit} trials are running or paused; ` +
      `${left} more can start (the limit is ${source}).`;
  }
  return { badge: `Load ${running} / ${limit}`, title, warning };
}

/** The load badge and warning of the console, refreshed with the trials list. */
export class LoadView {
  /**
   * @param {HTMLElement} badge  the top bar's load element
   * @param {HTMLElement} warning  the warning line (hidden when the load is ok)
   * @param {{get: (path: string) => Promise<any>}} api
   */
  constructor(badge, warning, api) {
    this.badge = badge;
    this.warning = warning;
    this.api = api;
    this.load = null;
  }

  async refresh() {
    try {
      this.show(await this.api.get("/api/load"));
    } catch (err) {
      this.badge.textContent = "Load ?";
      this.badge.title = `cannot read the load: ${err.message}`;
      this.badge.dataset.level = "";
    }
  }

  show(load) {
    this.load = load;
    const said = describeLoad(load);
    this.badge.textContent = said.badge;
    this.badge.title = said.title;
    this.badge.dataset.level = load.level;
    this.badge.hidden = false;
    this.warning.textContent = said.warning;
    this.warning.dataset.level = load.level;
    this.warning.hidden = !said.warning;
  }
}
