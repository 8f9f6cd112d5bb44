// The participant's page: consent, instructions, practice, tasks, questionnaire, completion.
// It uses only the public API; answers go through a durable outbox.
import { ApiError, Outbox, newResponseId, request, sleep } from "./api.js";
import { animate, drawGrid, showPrefix } from "./grid.js";

const STEP_MS = 250;
const $ = (id) => document.getElementById(id);
const slug = decodeURIComponent(location.pathname.split("/").filter(Boolean).pop());
const params = new URLSearchParams(location.search);
const store = {
  get token() { return localStorage.getItem(`legibility:${slug}:token`); },
  set token(value) { localStorage.setItem(`legibility:${slug}:token`, value); },
  get started() { return localStorage.getItem(`legibility:${slug}:started`) === "1"; },
  set started(value) { localStorage.setItem(`legibility:${slug}:started`, value ? "1" : "0"); },
};
const outbox = new Outbox(`legibility:${slug}:outbox`);
let study = null;

function show(id) {
  for (const section of document.querySelectorAll("main > section")) section.hidden = section.id !== id;
  const heading = $(id).querySelector("h2");
  if (heading) { heading.tabIndex = -1; heading.focus({ preventScroll: true }); }
}

function setStatus(text) { $("status").textContent = text; }

function setProgress(progress) {
  if (!progress) return;
  const bar = document.querySelector(".progress");
  const pct = progress.total ? Math.round((100 * progress.done) / progress.total) : 0;
  bar.hidden = false;
  bar.setAttribute("aria-valuenow", String(pct));
  bar.setAttribute("aria-valuetext", `${progress.done} of ${progress.total} done`);
  bar.querySelector(".progress-bar").style.width = `${pct}%`;
}

function fail(error) {
  $("error-text").textContent = error.message || String(error);
  show("error");
}

// ------------------------------------------------------------ consent, join
async function begin() {
  study = await request("GET", `/api/v1/studies/${encodeURIComponent(slug)}`);
  document.title = study.title;
  $("title").textContent = study.title;
  if (store.token) { $("withdraw").hidden = false; return store.started ? loop() : instructions(); }
  $("consent-text").textContent = study.consent_text;
  show("consent");
  $("agree").onclick = () => join(true);
  $("decline").onclick = () => join(false);
}

async function join(consent) {
  const body = { consent };
  for (const key of ["PROLIFIC_PID", "STUDY_ID", "SESSION_ID"]) if (params.get(key)) body[key] = params.get(key);
  try {
    const joined = await request("POST", `/api/v1/studies/${encodeURIComponent(slug)}/participants`, { body });
    if (joined.status === "declined") { show("declined"); return; }
    store.token = joined.token;
    $("withdraw").hidden = false;
    instructions();
  } catch (error) { fail(error); }
}

function instructions() {
  $("instructions-text").textContent = study.instructions_text;
  $("practice-note").textContent = study.practice ? `You start with ${study.practice} practice round(s) that show the right answer.` : "";
  show("instructions");
  $("start").onclick = () => { store.started = true; loop(); };
}

// ------------------------------------------------------------------ main loop
async function loop() {
  let waitMs = 1000;
  for (;;) {
    await sendAnswers();
    let state;
    try {
      state = await request("GET", "/api/v1/participant/task", { token: store.token });
    } catch (error) {
      if (error instanceof ApiError && error.status === 401) { localStorage.clear(); location.reload(); return; }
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
      show("withdrawn");
      return;
    }
  }
}

async function sendAnswers() {
  if (outbox.size === 0) return;
  await outbox.flush(store.token, {
    onRetry: () => setStatus("Connection lost. Your answers are kept and will be sent when it is back."),
    onAck: () => setStatus(outbox.size ? "Sending your answers…" : ""),
  });
}

// ----------------------------------------------------------------------- task
function runTask(task) {
  return new Promise((resolve) => {
    show("task");
    const kinds = { practice: "Practice round: you will see the right answer.", attention: "", learning: "", judgement: "" };
    $("task-kind").textContent = kinds[task.kind] || "";
    $("feedback").textContent = "";
    $("confidence").hidden = true;
    const stopMode = task.mode === "stop";
    const shownAt = new Date().toISOString();
    let focusLost = false;
    const onBlur = () => { focusLost = true; };
    window.addEventListener("blur", onBlur);
    document.addEventListener("visibilitychange", onBlur);
    let chosen = null;
    let animationEnd = null;
    let stopStep = null;
    let stopTimeMs = null;
    let started = performance.now();
    let controller = null;
    let answered = false;

    const choose = (goalIndex) => {
      if (answered || chosen !== null || (stopMode && stopStep === null) || animationEnd === null) return;
      chosen = goalIndex;
      for (const button of $("choices").querySelectorAll("button")) button.setAttribute("aria-pressed", String(Number(button.dataset.goal) === goalIndex));
      if (task.ask_confidence) {
        $("confidence").hidden = false;
        $("confidence-buttons").querySelector("button").focus();
      } else submit(null);
    };
    const drawing = drawGrid($("grid"), task.grid, task.goals, { onGoal: choose });
    const choiceBar = $("choices");
    choiceBar.replaceChildren();
    task.goals.forEach((goal, i) => {
      const button = document.createElement("button");
      button.type = "button";
      button.dataset.goal = goal.index;
      button.className = "goal-button";
      button.style.setProperty("--goal-colour", goal.colour);
      button.textContent = `Goal ${i + 1}`;
      button.setAttribute("aria-label", `Goal ${i + 1}`);
      button.onclick = () => choose(goal.index);
      choiceBar.appendChild(button);
    });
    const confidenceBar = $("confidence-buttons");
    confidenceBar.replaceChildren();
    for (let c = 1; c <= 7; c++) {
      const button = document.createElement("button");
      button.type = "button";
      button.textContent = String(c);
      button.setAttribute("aria-label", `Confidence ${c} of 7`);
      button.onclick = () => submit(c);
      confidenceBar.appendChild(button);
    }
    const setChoicesEnabled = (enabled) => {
      for (const button of choiceBar.querySelectorAll("button")) button.disabled = !enabled;
    };

    const play = () => {
      started = performance.now();
      setChoicesEnabled(stopMode ? stopStep !== null : false);
      controller = animate(drawing, task.cells, STEP_MS);
      controller.done.then((k) => {
        if (animationEnd === null) animationEnd = performance.now();
        if (stopMode && stopStep === null) { stopStep = k; stopTimeMs = performance.now() - started; $("stop").hidden = true; }
        setChoicesEnabled(true);
        if (!answered) choiceBar.querySelector("button").focus();
      });
    };
    $("replay").onclick = () => { if (!stopMode || stopStep === null) { controller && controller.stop(); play(); } else showPrefix(drawing, task.cells, stopStep); };
    $("replay").hidden = stopMode;
    $("stop").hidden = !stopMode;
    $("stop").onclick = () => { if (controller && stopStep === null) controller.stop(); };

    const onKey = (event) => {
      if (answered) return;
      if (stopMode && event.key === " " && stopStep === null) { event.preventDefault(); controller.stop(); return; }
      const n = Number(event.key);
      if (!Number.isInteger(n) || n < 1) return;
      if (chosen !== null && task.ask_confidence && n <= 7) { submit(n); return; }
      if (chosen === null && n <= task.goals.length) choose(task.goals[n - 1].index);
    };
    document.addEventListener("keydown", onKey);

    const submit = async (confidence) => {
      if (answered || chosen === null) return;
      answered = true;
      setChoicesEnabled(false);
      for (const button of confidenceBar.querySelectorAll("button")) button.disabled = true;
      document.removeEventListener("keydown", onKey);
      window.removeEventListener("blur", onBlur);
      document.removeEventListener("visibilitychange", onBlur);
      const item = {
        response_id: newResponseId(),
        task_id: task.id,
        goal: chosen,
        response_time_ms: Math.round(performance.now() - animationEnd),
        client_shown_at: shownAt,
        client_answered_at: new Date().toISOString(),
        focus_lost: focusLost,
      };
      if (confidence !== null) item.confidence = confidence;
      if (stopMode) { item.stop_step = stopStep; item.stop_time_ms = Math.round(stopTimeMs); }
      outbox.add(item);
      if (task.kind === "practice") {
        await outbox.flush(store.token, {
          onAck: (_item, ack) => {
            if (!ack) return;
            const right = task.goals.findIndex((g) => g.index === ack.answer) + 1;
            $("feedback").textContent = ack.correct ? "Correct!" : `Not quite: the agent was heading to goal ${right}.`;
            drawing.goalNodes[right - 1].classList.add("highlight");
          },
          onRetry: () => setStatus("Connection lost. Your answer is kept and will be sent when it is back."),
        });
        await sleep(1500);
      }
      resolve();
    };
    play();
  });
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
        await request("POST", "/api/v1/participant/questionnaire", { token: store.token, body: { answers } });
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
  $("receipt").textContent = state.receipt;
  if (state.redirect_url) {
    $("redirect-note").hidden = false;
    $("redirect-link").href = state.redirect_url;
    setTimeout(() => { location.href = state.redirect_url; }, 5000);
  }
}

$("withdraw").onclick = async () => {
  if (!confirm("Withdraw from the study? Your answers will be deleted.")) return;
  try {
    await request("POST", "/api/v1/participant/withdraw", { token: store.token });
    show("withdrawn");
    $("withdraw").hidden = true;
  } catch (error) { fail(error); }
};

begin().catch(fail);
