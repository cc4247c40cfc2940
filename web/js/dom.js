// What every page module does with its own elements: find one by id (or say which is
// missing), and show or hide an error line.

/** The element with this id; throws naming the id when the page has none. */
export const $ = (id) => {
  const el = document.getElementById(id);
  if (!el) throw new Error(`the page has no element #${id}`);
  return el;
};

/** Show (or hide, for an empty text) an error line next to what it is about. */
export function setError(el, text) {
  el.hidden = !text;
  el.textContent = text || "";
}
