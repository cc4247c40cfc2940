// The participant page's entry: a trial link (?trial=ID&token=T) mounts one trial view
// (trialview.js); a session link (?session=ID&token=T) walks the session's steps
// (session.js), mounting a trial view for each trial step.

import { TrialView, stageElements } from "./trialview.js";

const params = new URLSearchParams(window.location.search);
if (params.has("session")) {
  const { SessionApp } = await import("./session.js");
  const app = new SessionApp(params.get("session"), params.get("token"));
  window.hrnSession = app; // the session's one app object (its trial view: window.hrnParticipant)
  app.start();
} else {
  const app = new TrialView(stageElements(), { trial: params.get("trial"), token: params.get("token") });
  window.hrnParticipant = app; // the one app object (tests and the console read its stats)
  app.start();
}
