// The participant's session (?session=ID&token=T): walks the steps the server keeps
// (GET /api/sessions/{id}): consent, instructions, practice, each trial (the trial view of
// trialview.js, started by "I'm ready"), each questionnaire, then a thank-you. The state is
// the server's alone: a reload, a closed laptop or a server restart lands on the current step.

import { Api, ApiError } from "./api.js";
import { renderMarkdown } from "./markdown.js";
import { QuestionnaireForm } from "./questionnaire.js";
import { TrialView, stageElements } from "./trialview.js";
import { $, setError } from "./dom.js";

/** How often the page asks the server for the session (ms): on a trial step, elsewhere. */
const POLL_TRIAL = 1000;
const POLL_PAGE = 3000;
/** The longest wait between retries while the server does not answer (ms). */
const RETRY_MAX = 5000;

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

/** A step's spec fields (the server spreads them into the step, or nests them in `spec`). */
export function specOf(step) {
  return { ...step, ...(step.spec ?? {}), data: step.data ?? step.spec?.data ?? {} };
}

/** The session walk: one app object for a session link. */
export class SessionApp {
  /**
   * @param {string|null} id  the session id
   * @param {string|null} token  the session token of the link
   */
  constructor(id, token) {
    this.id = id;
    this.token = token;
    this.api = new Api(token ?? "");
    this.session = null; // the server's view
    this.shown = null; // the key of the step on screen
    this.trialView = null; // the mounted trial view, on a trial step
    this.failures = 0;
    this.timer = null;
    this.busy = false; // a POST in flight
  }

  start() {
    this.sheet = $("session");
    this.body = $("session-body");
    this.progress = $("session-progress");
    this.banner = $("session-banner");
    this.card = $("trial-card");
    document.title = "Session";
    if (!this.id || !this.token) {
      this.page("This page opens from a session link", "Ask the experimenter for your link.");
      return;
    }
    $("ready").addEventListener("click", () => this.ready());
    window.addEventListener("focus", () => this.load());
    this.load();
  }

  // -- the server's view ---------------------------------------------------------------------

  /** Fetch the session and show its current step; schedules the next poll. */
  async load() {
    clearTimeout(this.timer);
    let s;
    try {
      s = await this.api.get(`/api/sessions/${encodeURIComponent(this.id)}`);
    } catch (err) {
      this.failed(err);
      return;
    }
    this.failures = 0;
    this.banner.hidden = true;
    this.session = s;
    this.render();
    const step = this.currentStep();
    const live = s.state === "active";
    if (live) this.timer = setTimeout(() => this.load(), step && isTrial(step) ? POLL_TRIAL : POLL_PAGE);
  }

  failed(err) {
    if (err instanceof ApiError && [401, 403, 404].includes(err.status)) {
      this.unmountTrial();
      this.page("This link does not open a session", `${err.text}. Ask the experimenter for a new link.`);
      this.shown = "refused";
      return;
    }
    // The server is away (restarting?): keep what is on screen, say so, and retry.
    this.failures += 1;
    this.banner.hidden = false;
    this.banner.textContent = "The server does not answer; trying again…";
    const wait = Math.min(RETRY_MAX, 500 * 2 ** Math.min(this.failures, 4));
    this.timer = setTimeout(() => this.load(), wait);
  }

  currentStep() {
    const s = this.session;
    if (!s) return null;
    // `current` is the current step (or, in a list, its index)
    const index = typeof s.current === "object" && s.current !== null ? s.current.index : s.current;
    const listed = s.steps.find((x) => x.index === index) ?? null;
    const step = typeof s.current === "object" && s.current !== null ? { ...listed, ...s.current } : listed;
    return step ? specOf(step) : null;
  }

  /** Trials in the session (practice not counted). */
  trialCount() {
    return this.session.progress?.trials ?? this.session.steps.filter((x) => x.kind === "trial").length;
  }

  /** "Trial 2 of 4" for a trial step (or the trial a questionnaire is about). */
  trialLabel(step) {
    if (step.practice || step.kind === "practice") return "Practice trial";
    return `Trial ${step.position ?? this.session.progress?.trial ?? "?"} of ${this.trialCount()}`;
  }

  render() {
    const s = this.session;
    const step = this.currentStep();
    const key =
      s.state !== "active" ? `session:${s.state}` : `${step.index}:${step.kind}:${step.state}:${step.trial ?? ""}`;
    document.body.dataset.step = s.state !== "active" ? s.state : step.kind === "done" ? "finished" : step.kind;
    document.body.dataset.index = String(step?.index ?? "");
    if (key === this.shown) {
      if (this.trialView) this.trialChanged();
      return;
    }
    this.shown = key;
    this.unmountTrial();
    if (s.state === "declined") {
      this.page("You declined", "Nothing about you was recorded. Thank you for your time; you may close this page.");
    } else if (s.state === "abandoned") {
      this.page("This session has ended", "The experimenter ended the session. You may close this page.");
    } else if (s.state === "finished" || step.kind === "done") {
      this.page("Thank you", "The session is complete. Thank you for taking part; you may close this page.");
    } else if (step.kind === "consent") this.consent(step);
    else if (step.kind === "instructions") this.instructions(step, 0);
    else if (step.kind === "questionnaire") this.questionnaire(step);
    else if (isTrial(step)) {
      if (step.state === "interrupted") this.interrupted(step);
      else this.mountTrial(step);
    } else throw new Error(`unknown session step kind ${JSON.stringify(step.kind)}`);
  }

  // -- pages ---------------------------------------------------------------------------------

  /** Show the page sheet with a heading, content and actions (the field hidden). */
  sheetOf(title, progress, ...content) {
    $("stage").hidden = true;
    this.card.hidden = true;
    this.sheet.hidden = false;
    this.progress.textContent = progress ?? "";
    this.progress.hidden = !progress;
    const h = make("h1", { id: "step-title", text: title, tabIndex: -1 });
    this.body.replaceChildren(h, ...content);
    this.sheet.scrollTop = 0;
    h.focus({ preventScroll: true });
    $("live").textContent = title;
  }

  page(title, text) {
    this.sheetOf(title, null, make("p", { class: "lead", text }));
  }

  actions(...buttons) {
    return make("div", { class: "actions" }, ...buttons);
  }

  error() {
    return make("p", { class: "form-error", id: "step-error", role: "alert", hidden: true });
  }

  showError(text) {
    const el = document.getElementById("step-error");
    if (!el) return;
    el.hidden = !text;
    el.textContent = text ?? "";
  }

  consent(step) {
    const text = step.data.text ?? step.data.consent ?? "";
    const agree = make("button", { type: "button", class: "primary", id: "consent-accept", text: "I agree" });
    const decline = make("button", { type: "button", id: "consent-decline", text: "I do not agree" });
    agree.addEventListener("click", () => this.post(step, { accept: true }));
    decline.addEventListener("click", () => this.post(step, { accept: false }));
    this.sheetOf(
      step.data.title || "Consent",
      null,
      make("div", { class: "markdown" }, renderMarkdown(text)),
      this.error(),
      this.actions(decline, agree),
    );
  }

  instructions(step, at) {
    const pages = step.data.pages ?? step.data.instructions ?? [];
    const last = at >= pages.length - 1;
    const back = make("button", { type: "button", id: "instructions-back", text: "Back", disabled: at === 0 });
    const next = make("button", { type: "button", class: "primary", id: "instructions-next", text: last ? "Begin" : "Next" });
    back.addEventListener("click", () => this.instructions(step, at - 1));
    next.addEventListener("click", () => (last ? this.post(step, {}) : this.instructions(step, at + 1)));
    this.sheetOf(
      "Instructions",
      pages.length > 1 ? `Page ${at + 1} of ${pages.length}` : null,
      make("div", { class: "markdown" }, renderMarkdown(pages[at] ?? "")),
      this.error(),
      this.actions(back, next),
    );
  }

  questionnaire(step) {
    const items = step.data.items ?? [];
    const form = new QuestionnaireForm(items);
    this.form = form;
    const about = step.for_step ?? null;
    const trialStep = about === null ? null : this.session.steps.find((x) => x.index === about);
    const pairs = items.length > 0 && items.every((i) => i.kind === "pair");
    const tlx = items.some((i) => i.kind === "tlx");
    let title = "Questions";
    let lead = "Please answer every question.";
    if (pairs) {
      title = "Which mattered more?";
      lead = `${items[0].label ?? "Which of the two contributed more to the workload of the task?"} For each of the ${items.length} pairs, click one.`;
      form.element.classList.add("pairs");
    } else if (tlx) {
      title = "Workload";
      lead = "Rate the trial you just did on each scale: click the scale at the point that matches your experience.";
    }
    const submit = make("button", { type: "submit", class: "primary", id: "questionnaire-submit", text: "Continue" });
    const el = make("form", { class: "questionnaire-form", noValidate: true }, make("p", { class: "lead", text: lead }), form.element, this.error(), this.actions(submit));
    el.addEventListener("submit", (e) => {
      e.preventDefault();
      let answers;
      try {
        answers = form.value();
      } catch (err) {
        this.showError(err.message);
        return;
      }
      this.showError("");
      this.post(step, { answers }, form);
    });
    const progress = trialStep ? `About ${this.trialLabel(specOf(trialStep)).replace(/^Trial/, "trial").replace(/^Practice/, "the practice")}` : null;
    this.sheetOf(title, progress, el);
  }

  interrupted(step) {
    const repeat = make("button", { type: "button", class: "primary", id: "trial-repeat", text: "Repeat this trial" });
    repeat.addEventListener("click", () => this.post(step, { repeat: true }));
    this.sheetOf(
      "This trial was interrupted",
      this.trialLabel(step),
      make("p", { class: "lead", text: "The trial stopped before its end (the connection or the server went away). Please do it again from the start." }),
      this.error(),
      this.actions(repeat),
    );
  }

  // -- trial steps ---------------------------------------------------------------------------

  mountTrial(step) {
    $("stage").hidden = false;
    this.sheet.hidden = true;
    this.progress.hidden = true;
    $("trial-progress").textContent = this.trialLabel(step);
    $("trial-progress").hidden = false;
    this.trialStep = step;
    if (!step.trial || !step.participant_token) {
      this.trialCard("Preparing the trial…", "One moment.", false);
      return;
    }
    const view = new TrialView(stageElements(), {
      trial: step.trial,
      token: step.participant_token,
      texts: {
        created: null, // the trial card with "I'm ready" instead
        finished: ["Trial complete", "One moment…"],
        interrupted: ["Interrupted", "One moment…"],
      },
      onChange: () => this.trialChanged(),
    });
    this.trialView = view;
    window.hrnParticipant = view; // the trial view's app object, as on a trial link
    this.readySent = false;
    view.start();
    this.trialChanged();
  }

  unmountTrial() {
    if (this.trialView) this.trialView.stop();
    this.trialView = null;
    this.card.hidden = true;
    $("trial-progress").hidden = true;
  }

  /** The trial card (over the field, in the created state): what to do, and "I'm ready". */
  trialCard(title, text, withButton, enabled = false) {
    this.card.hidden = false;
    $("trial-card-title").textContent = title;
    $("trial-card-text").textContent = text;
    const ready = $("ready");
    ready.hidden = !withButton;
    const was = ready.disabled;
    ready.disabled = !enabled;
    if (enabled && was) ready.focus({ preventScroll: true }); // Enter or Space starts it
  }

  trialChanged() {
    const view = this.trialView;
    if (!view) return;
    const step = this.trialStep;
    if (view.state === "created") {
      const joined = view.connected && view.hello !== null;
      const text = joined
        ? "Press and drag anywhere to move the blue dot onto the red one. The trial starts when you press the button."
        : "Connecting to the trial…";
      this.trialCard(step.practice ? "Practice trial" : this.trialLabel(step), text, true, joined && !this.readySent);
    } else {
      this.card.hidden = true;
      if (view.state === "finished" || view.state === "interrupted" || view.refused) {
        clearTimeout(this.timer);
        this.timer = setTimeout(() => this.load(), 300); // the session moves on by itself
      }
    }
  }

  async ready() {
    const step = this.trialStep;
    if (!step || this.readySent) return;
    this.readySent = true;
    $("ready").disabled = true;
    setError($("trial-card-error"), "");
    try {
      await this.api.post(this.stepPath(step), { ready: true });
    } catch (err) {
      this.readySent = false;
      setError($("trial-card-error"), err instanceof ApiError ? err.text : err.message);
      this.trialChanged();
      if (err instanceof ApiError && err.status === 409) this.load();
    }
  }

  // -- completing steps ----------------------------------------------------------------------

  stepPath(step) {
    return `/api/sessions/${encodeURIComponent(this.id)}/steps/${step.index}`;
  }

  /** Complete a step; then show what comes next. A 422 goes to the form's items. */
  async post(step, body, form = null) {
    if (this.busy) return;
    this.busy = true;
    for (const b of this.body.querySelectorAll("button")) b.disabled = true;
    try {
      await this.api.post(this.stepPath(step), body);
    } catch (err) {
      this.busy = false;
      for (const b of this.body.querySelectorAll("button")) b.disabled = false;
      if (err instanceof ApiError && err.status === 422 && form) {
        const rest = form.showProblems(err.problems);
        this.showError(rest.length ? rest.join("\n") : "Some answers were not accepted: see the questions marked.");
        return;
      }
      if (err instanceof ApiError && err.status === 409) {
        this.shown = null; // another tab (or the server) moved on: show where the session is
        this.load();
        return;
      }
      this.showError(err instanceof ApiError && err.status === 0 ? "The server did not answer. Please try again." : err.text ?? err.message);
      return;
    }
    this.busy = false;
    await this.load();
  }
}

function isTrial(step) {
  return step.kind === "trial" || step.kind === "practice";
}

