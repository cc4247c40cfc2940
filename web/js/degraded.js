// The degraded mark of a trial in the console's trials list: a trial whose timing fell
// short of the server's degraded rule (server/degraded.py) gets a warning sign after its
// state, the reasons in its tooltip and label, and data-degraded on its row. A trial not
// judged yet (null: running, never started) or judged fine ([]) gets none.

/** Mark (or unmark) the row of a trial in its state cell from the API's `degraded`. */
export function markDegraded(row, cell, degraded) {
  const reasons = Array.isArray(degraded) ? degraded : [];
  cell.querySelector(".degraded-mark")?.remove();
  if (!reasons.length) {
    delete row.dataset.degraded;
    return;
  }
  row.dataset.degraded = String(reasons.length);
  const mark = document.createElement("span");
  mark.className = "degraded-mark";
  mark.textContent = "⚠";
  const text = `degraded: ${reasons.join("; ")}`;
  mark.title = text;
  mark.setAttribute("role", "img");
  mark.setAttribute("aria-label", text);
  cell.append(mark);
}
