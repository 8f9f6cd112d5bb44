// The participant's page: consent, instructions, practice, tasks, questionnaire, completion.
// It uses only the public API; answers go through a durable outbox.
import { ApiError, Outbox, ParticipantStore, newResponseId, request, sleep } from "./api.js";
import { CONFIDENCE_MAX, CONFIDENCE_MIN, SnippetKind, SnippetMode } from "./constants.js";
import { workspaceOf } from "./workspace.js";

const $ = (id) => document.getElementById(id);
const slug = decodeURIComponent(location.pathname.split("/").filter(Boolean).pop());
const params = new URLSearchParams(location.search);
// `preview`: a preview link's token (the researcher's own test run, as a pilot participant).
const IDS = ["PROLIFIC_PID", "STUDY_ID", "SESSION_ID", "preview"];
// One participation per study and external id: another PROLIFIC_PID in the URL is another person.
const store = new ParticipantStore(slug, params.get("PROLIFIC_PID"));
const outbox = new Outbox(store);
let study = null;
let stepMs = 250;
let speed = 2;  // planes: the agent's speed, plane units per second
let redirectTimer = null;

function show(id) {
  for (const section of document.querySelectorAll("main > section")) section.hidden = section.id !== id;
  const heading = $(id).querySelector("h2");
  if (heading) { heading.tabIndex = -1; heading.focus({ preventScroll: true }); }
}

function setStatus(text) { $("status").textContent = text; }

function setProgress(progress) {
  if (!progress) return;
  // Every screen counts: practice rounds, attention checks and tasks.
  const done = progress.screens_done ?? progress.done;
  const total = progress.screens_total ?? progress.total;
  const bar = document.querySelector(".progress");
  const pct = total ? Math.round((100 * done) / total) : 0;
  bar.hidden = false;
  bar.setAttribute("aria-valuenow", String(pct));
  bar.setAttribute("aria-valuetext", `${done} of ${total} done`);
  bar.querySelector(".progress-bar").style.width = `${pct}%`;
  $("progress-text").textContent = `${done} of ${total} done`;
}

function fail(error) {
  $("error-text").textContent = error.message || String(error);
  show("error");
}

function redirectSoon(url, noteId, linkId) {
  $(noteId).hidden = false;
  $(linkId).href = url;
  clearTimeout(redirectTimer);
  redirectTimer = setTimeout(() => { location.href = url; }, 5000);
}

/**
 * Answers an older version of this page queued under `legibility:<study>:` (storage per
 * study only): they are sent once, with the token they were queued under, and then only
 * those keys are removed. A refusal that re-sending could fix leaves them in place.
 */
async function flushLegacyOutbox() {
  const legacy = Object.create(ParticipantStore.prototype);
  legacy.prefix = `legibility:${slug}:`;
  const old = new Outbox(legacy);
  const token = legacy.token;
  if (old.size === 0 || !token) return;
  const ended = async () => { throw new ApiError(401, { error: "unauthorized", message: "old token" }); };
  await old.flush({ token: () => token, reauth: ended });
  for (const name of ["token", "outbox", "started"]) legacy.set(name, null);
}

// ------------------------------------------------------------ consent, join
async function begin() {
  study = await request("GET", `/api/v1/studies/${encodeURIComponent(slug)}`);
  document.title = study.title;
  $("title").textContent = study.title;
  stepMs = study.animation_step_ms || stepMs;
  speed = study.animation_speed || speed;
  if (store.get("declined") === "1") return declined();
  if (store.get("withdrawn") === "1") { show("withdrawn"); return; }
  if (store.token) { $("withdraw").hidden = false; return store.get("started") === "1" ? loop() : instructions(); }
  // Said before consent, not after: a join without the platform's id would be refused.
  if (study.external_id_required && !params.get("PROLIFIC_PID")) { show("missing-id"); return; }
  // A study nobody can join now says so before consent too (only a preview link joins a draft).
  if ((study.status === "draft" && !params.get("preview")) || study.status === "paused") {
    $("not-open-text").textContent = study.status === "draft"
      ? "This study has not started yet. Please try again later, or ask the researcher for the right link."
      : "This study is paused for a moment. Please try again later.";
    show("not-open");
    return;
  }
  $("consent-text").textContent = study.consent_text;
  show("consent");
  $("agree").onclick = () => join(true);
  $("decline").onclick = () => join(false);
}

function joinBody(consent) {
  // A re-join sends the ids of the first join (its SESSION_ID proves it is the same attempt).
  const ids = store.getJSON("ids", null) || Object.fromEntries(IDS.filter((k) => params.get(k)).map((k) => [k, params.get(k)]));
  return { consent, ...ids };
}

async function join(consent) {
  const body = joinBody(consent);
  try {
    const joined = await request("POST", `/api/v1/studies/${encodeURIComponent(slug)}/participants`, { body });
    if (joined.status === "declined") { store.set("declined", "1"); declined(); return; }
    store.setJSON("ids", Object.fromEntries(IDS.filter((k) => body[k]).map((k) => [k, body[k]])));
    store.token = joined.token;
    $("withdraw").hidden = false;
    if (joined.resumed) {
      // The same participation on another device (or after clearing this one): carry on.
      store.set("started", "1");
      $("notice").textContent = "Welcome back: you continue where you left off.";
      loop();
    } else instructions();
  } catch (error) { refusedForGood(error); }
}

function declined() {
  show("declined");
  $("declined-close").hidden = Boolean(study.no_consent_url);
  if (study.no_consent_url) redirectSoon(study.no_consent_url, "declined-redirect-note", "declined-redirect-link");
  $("reconsider").onclick = () => {
    clearTimeout(redirectTimer);
    store.set("declined", null);
    $("declined-redirect-note").hidden = true;
    flushLegacyOutbox().catch(() => {});
begin().catch(fail);
  };
}

/** After a 401: join again with the same ids; resolves with the new token. */
async function reauth() {
  if (!store.getJSON("ids", null) || !store.getJSON("ids", {}).PROLIFIC_PID) {
    throw new ApiError(401, { error: "unauthorized", message: "This session has ended. If you withdrew, nothing more is needed." });
  }
  const joined = await request("POST", `/api/v1/studies/${encodeURIComponent(slug)}/participants`, { body: joinBody(true) });
  store.token = joined.token;
  return joined.token;
}
const auth = { token: () => store.token, reauth };

/** A call with the participant's token; after a 401, join again once and repeat it. */
async function authed(call) {
  try { return await call(store.token); } catch (error) {
    if (!(error instanceof ApiError) || error.status !== 401) throw error;
    return call(await reauth());
  }
}

// The study's own texts name what moves ("a robot", "an agent"); the page's fixed texts say "it".
function instructions() {
  $("instructions-text").textContent = study.instructions_text;
  const stopMode = study.mode === SnippetMode.STOP;
  $("how-to-answer").textContent = stopMode
    ? "Each time, it starts at S and keeps moving. Press Stop (or the space bar) as soon as you think you know "
      + "which goal it is heading to; then click that goal, or press its number key."
    : "Each time, it starts at S and moves a few steps. Click the goal you think it is heading to, "
      + "or press its number key. Replay shows the steps again.";
  if (study.ask_confidence) $("how-to-answer").textContent += ` Then say how sure you are, from ${CONFIDENCE_MIN} (guessing) to ${CONFIDENCE_MAX} (certain).`;
  const rounds = study.practice === 1 ? "1 practice round that shows" : `${study.practice} practice rounds that show`;
  $("practice-note").textContent = study.practice ? `You start with ${rounds} the right answer.` : "";
  show("instructions");
  $("start").onclick = () => { store.set("started", "1"); loop(); };
}

function withdrawn() {
  store.set("withdrawn", "1");
  $("withdraw").hidden = true;
  show("withdrawn");
}

// ------------------------------------------------------------------ main loop
function refusedForGood(error) {
  if (error instanceof ApiError && error.body && error.body.error === "withdrawn") { withdrawn(); return true; }
  fail(error);
  return true;
}

async function loop() {
  let waitMs = 1000;
  for (;;) {
    if (store.get("withdrawn") === "1") return;  // withdrawn meanwhile (the button): ask nothing more
    try { await sendAnswers(); } catch (error) { refusedForGood(error); return; }
    let state;
    try {
      state = await request("GET", "/api/v1/participant/task", { token: store.token });
    } catch (error) {
      if (error instanceof ApiError && error.body && error.body.error === "withdrawn") { withdrawn(); return; }
      if (error instanceof ApiError && error.status === 401) {
        try { await reauth(); continue; } catch (again) {
          if (!(again instanceof ApiError) || again.status >= 500) { await sleep(waitMs); continue; }
          refusedForGood(again);
          return;
        }
      }
      setStatus("Connection lost; trying again…");
      await sleep(waitMs);
      waitMs = Math.min(waitMs * 2, 10000);
      continue;
    }
    setStatus("");
    setProgress(state.progress);
    if (state.status === "task") {
      waitMs = 1000;
      await runTask(state.task);
    } else if (state.status === "wait") {
      show("wait");
      await sleep(Math.min(Math.max(1000 * (state.retry_after || 2), waitMs), 15000));
      waitMs = Math.min(waitMs * 1.5, 15000);
    } else if (state.status === "questionnaire") {
      await questionnaire(state.questions);
    } else if (state.status === "done") {
      return finish(state);
    } else if (state.status === "withdrawn") {
      withdrawn();
      return;
    }
  }
}

const flushHandlers = {
  onRetry: () => setStatus("Connection lost. Your answers are kept and will be sent when it is back."),
  onAck: () => setStatus(outbox.size ? "Sending your answers…" : ""),
  onDrop: (_item, error) => {
    const code = error.body && error.body.error;
    $("notice").textContent = code === "already_answered" ? "That snippet was already answered (on another device?); here is the next one."
      : code === "task_expired" ? "The time for that snippet ran out; here is the next one."
        : "The server could not take that answer; here is the next snippet.";
  },
};

async function sendAnswers() {
  if (outbox.size === 0) return;
  await outbox.flush(auth, flushHandlers);
}

// ----------------------------------------------------------------------- task
const TASK_KINDS = { practice: "Practice round: you will see the right answer.", attention: "", learning: "", judgement: "" };

// One snippet on screen: the agent's steps play, the participant names a goal (in stop mode
// after stopping), perhaps a confidence, and the answer goes to the outbox. `t` is its state.
function runTask(task) {
  return new Promise((resolve) => {
    show("task");
    $("task-kind").textContent = TASK_KINDS[task.kind] || "";
    $("feedback").textContent = "";
    $("confidence").hidden = true;
    const t = {
      task, resolve, stopMode: task.mode === SnippetMode.STOP, shownAt: new Date().toISOString(), focus: watchFocus(),
      chosen: null, animationEnd: null, stopStep: null, stopFraction: null, stopTimeMs: null, started: performance.now(),
      controller: null, answered: false, workspace: workspaceOf(task),
    };
    t.choose = (goalIndex) => chooseGoal(t, goalIndex);
    t.submit = (confidence) => submitAnswer(t, confidence);
    t.drawing = t.workspace.draw($("grid"), t.workspace.shown, task.goals, { onGoal: t.choose });
    t.choiceBar = goalButtons(task.goals, t.choose);
    t.confidenceBar = confidenceButtons(t.submit);
    $("replay").onclick = () => { if (t.controller) t.controller.stop(); play(t); };
    $("replay").hidden = t.stopMode;
    $("stop").hidden = !t.stopMode;
    $("stop").onclick = () => { if (t.controller && t.stopStep === null) t.controller.stop(); };
    t.onKey = (event) => taskKey(t, event);
    document.addEventListener("keydown", t.onKey);
    play(t);
  });
}

// Whether the page lost focus while the snippet was shown (paradata).
function watchFocus() {
  const focus = { lost: false };
  const onBlur = () => { focus.lost = true; };
  window.addEventListener("blur", onBlur);
  document.addEventListener("visibilitychange", onBlur);
  focus.stop = () => {
    window.removeEventListener("blur", onBlur);
    document.removeEventListener("visibilitychange", onBlur);
  };
  return focus;
}

function goalButtons(goals, choose) {
  const choiceBar = $("choices");
  choiceBar.replaceChildren();
  goals.forEach((goal, i) => {
    const button = document.createElement("button");
    button.type = "button";
    button.dataset.goal = goal.index;
    button.className = "goal-button";
    // a disc of the goal's colour beside its number, as on the grid (text stays dark on white)
    const swatch = document.createElement("span");
    swatch.className = "swatch";
    swatch.style.setProperty("--goal-colour", goal.colour);
    button.append(swatch, `Goal ${i + 1}`);
    button.setAttribute("aria-label", `Goal ${i + 1}`);
    button.onclick = () => choose(goal.index);
    choiceBar.appendChild(button);
  });
  return choiceBar;
}

function confidenceButtons(submit) {
  const confidenceBar = $("confidence-buttons");
  confidenceBar.replaceChildren();
  for (let c = CONFIDENCE_MIN; c <= CONFIDENCE_MAX; c++) {
    const button = document.createElement("button");
    button.type = "button";
    button.textContent = String(c);
    button.setAttribute("aria-label", `Confidence ${c} of ${CONFIDENCE_MAX}`);
    button.onclick = () => submit(c);
    confidenceBar.appendChild(button);
  }
  return confidenceBar;
}

function setChoicesEnabled(t, enabled) {
  for (const button of t.choiceBar.querySelectorAll("button")) button.disabled = !enabled;
}

// Play the agent's motion (after a stop, a replay shows it up to the stop again).
function play(t) {
  t.started = performance.now();
  setChoicesEnabled(t, t.stopMode ? t.stopStep !== null : false);
  const until = t.stopFraction === null ? 1 : t.stopFraction;
  t.controller = t.workspace.animate(t.drawing, t.task.cells, { stepMs, speed, until });
  t.controller.done.then(({ step, fraction }) => {
    if (t.animationEnd === null) t.animationEnd = performance.now();
    if (t.stopMode && t.stopStep === null) {
      t.stopStep = step; t.stopFraction = fraction; t.stopTimeMs = performance.now() - t.started;
      $("stop").hidden = true; $("replay").hidden = false;
    }
    setChoicesEnabled(t, !t.answered);
    if (!t.answered && t.chosen === null) t.choiceBar.querySelector("button").focus({ preventScroll: true });
  });
}

function chooseGoal(t, goalIndex) {
  if (t.answered || t.chosen !== null || (t.stopMode && t.stopStep === null) || t.animationEnd === null) return;
  t.chosen = goalIndex;
  for (const button of t.choiceBar.querySelectorAll("button")) button.setAttribute("aria-pressed", String(Number(button.dataset.goal) === goalIndex));
  if (t.task.ask_confidence) {
    $("confidence").hidden = false;
    t.confidenceBar.querySelector("button").focus({ preventScroll: true });
  } else t.submit(null);
}

// Keys: space stops (stop mode); a digit names a goal, then (if asked) the confidence.
function taskKey(t, event) {
  if (t.answered) return;
  if (t.stopMode && event.key === " " && t.stopStep === null) { event.preventDefault(); t.controller.stop(); return; }
  const n = Number(event.key);
  if (!Number.isInteger(n) || n < 1) return;
  if (t.chosen !== null && t.task.ask_confidence && n >= CONFIDENCE_MIN && n <= CONFIDENCE_MAX) { t.submit(n); return; }
  if (t.chosen === null && n <= t.task.goals.length) t.choose(t.task.goals[n - 1].index);
}

async function submitAnswer(t, confidence) {
  if (t.answered || t.chosen === null) return;
  t.answered = true;
  $("notice").textContent = "";
  setChoicesEnabled(t, false);
  for (const button of t.confidenceBar.querySelectorAll("button")) button.disabled = true;
  document.removeEventListener("keydown", t.onKey);
  t.focus.stop();
  outbox.add(answerItem(t, confidence));
  if (t.task.kind === SnippetKind.PRACTICE) await practiceFeedback(t.task, t.drawing);
  t.resolve();
}

function answerItem(t, confidence) {
  const item = {
    response_id: newResponseId(),
    task_id: t.task.id,
    goal: t.chosen,
    response_time_ms: Math.round(performance.now() - t.animationEnd),
    client_shown_at: t.shownAt,
    client_answered_at: new Date().toISOString(),
    focus_lost: t.focus.lost,
  };
  if (confidence !== null) item.confidence = confidence;
  if (t.stopMode) {
    item.stop_step = t.stopStep;
    item.stop_time_ms = Math.round(t.stopTimeMs);
    item.fraction_shown = Math.min(1, Math.max(0, t.stopFraction));
  }
  return item;
}

// A practice answer is sent at once, and the right goal shown for a moment.
async function practiceFeedback(task, drawing) {
  const feedback = {
    ...flushHandlers,
    onAck: (_item, ack) => {
      if (!ack) return;
      const right = task.goals.findIndex((g) => g.index === ack.answer) + 1;
      $("feedback").textContent = ack.correct ? "Correct!" : `Not quite: it was heading to goal ${right}.`;
      drawing.goalNodes[right - 1].classList.add("highlight");
    },
  };
  try { await outbox.flush(auth, feedback); } catch { /* the main loop reports it */ }
  await sleep(1500);
}

// -------------------------------------------------------------- questionnaire
function questionnaire(questions) {
  return new Promise((resolve) => {
    show("questionnaire");
    const form = $("questionnaire-form");
    form.replaceChildren();
    for (const q of questions) {
      const wrapper = document.createElement("div");
      wrapper.className = "question";
      const id = `q-${q.id}`;
      const label = document.createElement("label");
      label.htmlFor = id;
      label.textContent = q.text + (q.required ? "" : " (optional)");
      wrapper.appendChild(label);
      let input;
      if (q.kind === "choice" || q.kind === "likert") {
        input = document.createElement("select");
        const options = q.kind === "likert" ? ["1", "2", "3", "4", "5", "6", "7"] : q.options || [];
        input.appendChild(new Option("Choose…", ""));
        for (const option of options) input.appendChild(new Option(option, option));
      } else {
        input = document.createElement("textarea");
        input.rows = 3;
      }
      input.id = id;
      input.name = q.id;
      input.required = q.required;
      wrapper.appendChild(input);
      form.appendChild(wrapper);
    }
    const button = document.createElement("button");
    button.type = "submit";
    button.textContent = "Send";
    form.appendChild(button);
    form.onsubmit = async (event) => {
      event.preventDefault();
      const answers = {};
      for (const q of questions) answers[q.id] = form.elements[q.id].value;
      button.disabled = true;
      try {
        await authed((token) => request("POST", "/api/v1/participant/questionnaire", { token, body: { answers } }));
        resolve();
      } catch (error) {
        $("questionnaire-error").textContent = error.message;
        button.disabled = false;
      }
    };
  });
}

// --------------------------------------------------------------------- finish
function finish(state) {
  show("done");
  $("withdraw").hidden = true;
  $("completion-code").textContent = state.completion_code;
  $("screened-out-note").hidden = state.outcome !== "screened_out";
  $("receipt").textContent = state.receipt;
  $("no-redirect-note").hidden = Boolean(state.redirect_url);
  if (state.redirect_url) redirectSoon(state.redirect_url, "redirect-note", "redirect-link");
}

$("withdraw").onclick = async () => {
  if (!confirm("Withdraw from the study? Your answers will be deleted.")) return;
  try {
    await authed((token) => request("POST", "/api/v1/participant/withdraw", { token }));
    withdrawn();
  } catch (error) { refusedForGood(error); }
};

flushLegacyOutbox().catch(() => {});
begin().catch(fail);
