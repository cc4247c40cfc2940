// A tiny Markdown renderer for the study's texts (consent, instructions): headings,
// paragraphs, emphasis, inline code and lists, built as DOM nodes from text. It never
// assigns innerHTML, so a study file cannot put markup or scripts into the page.

/** Inline spans: **strong**, *em* or _em_, `code`; everything else is text. */
const INLINE = /(\*\*[^*]+\*\*|__[^_]+__|\*[^*\s][^*]*\*|_[^_\s][^_]*_|`[^`]+`)/;

/**
 * Append a line's inline content to `parent`.
 * @param {HTMLElement} parent
 * @param {string} text
 */
function inline(parent, text) {
  for (const piece of text.split(INLINE)) {
    if (!piece) continue;
    let el = null;
    let inner = piece;
    if (/^(\*\*|__).+\1$/.test(piece)) {
      el = document.createElement("strong");
      inner = piece.slice(2, -2);
    } else if (/^`.+`$/.test(piece)) {
      el = document.createElement("code");
      el.textContent = piece.slice(1, -1);
      parent.append(el);
      continue;
    } else if (/^([*_]).+\1$/.test(piece) && piece.length > 2) {
      el = document.createElement("em");
      inner = piece.slice(1, -1);
    }
    if (el) {
      inline(el, inner);
      parent.append(el);
    } else parent.append(document.createTextNode(piece));
  }
}

/**
 * Render Markdown text into a fragment of safe DOM nodes.
 * @param {string} text
 * @returns {DocumentFragment}
 */
export function renderMarkdown(text) {
  const out = document.createDocumentFragment();
  let para = null; // lines of the open paragraph
  let list = null; // the open <ul>/<ol>
  const flush = () => {
    if (para) {
      const p = document.createElement("p");
      inline(p, para.join(" "));
      out.append(p);
    }
    para = null;
  };
  for (const raw of String(text ?? "").split(/\r?\n/)) {
    const line = raw.trim();
    const heading = /^(#{1,4})\s+(.*)$/.exec(line);
    const bullet = /^[-*+]\s+(.*)$/.exec(line);
    const number = /^\d+[.)]\s+(.*)$/.exec(line);
    if (!line) {
      flush();
      list = null;
    } else if (heading) {
      flush();
      list = null;
      const h = document.createElement(`h${Math.min(heading[1].length + 1, 5)}`);
      inline(h, heading[2]);
      out.append(h);
    } else if (bullet || number) {
      flush();
      const tag = bullet ? "UL" : "OL";
      if (!list || list.tagName !== tag) {
        list = document.createElement(tag.toLowerCase());
        out.append(list);
      }
      const li = document.createElement("li");
      inline(li, (bullet ?? number)[1]);
      list.append(li);
    } else if (list && /^\s{2,}/.test(raw)) {
      list.lastElementChild.append(document.createTextNode(" "));
      inline(list.lastElementChild, line); // a continued list item
    } else {
      list = null;
      (para ??= []).push(line);
    }
  }
  flush();
  return out;
}
