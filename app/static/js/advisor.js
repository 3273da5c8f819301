// The advisor view: state in, recommendation drawn, the operator's plan scored on every change
// (POST /evaluate, no reload), feedback recorded (POST /feedback).

import { ApiError, request, storeKey, storedKey } from "./api.js";
import { drawCutterhead, layout } from "./cutterhead.js";

const $ = (id) => document.getElementById(id);
const pageData = JSON.parse($("page-data").textContent);
const models = new Map(pageData.models.map((m) => [m.id, m]));

const state = {
  model: null, // the model row the shown recommendation came from
  geometry: null,
  life: [],
  blocky: [],
  rec: null, // the recommendation the feedback will refer to
  decisionId: null, // the decision in force on it: a new one is sent as its correction
  modelTargets: [], // the answer's plan: the model's, or the planner's at an entry with it
  advisedBy: "model", // whose plan that is, in the buttons' words
  ruleTargets: [],
  targets: [],
  after: null, // life after the operator's plan, from the last what-if
  selected: -1,
  showAfter: false,
  evalSeq: 0,
};

// ---------------------------------------------------------------- messages

function showError(message) {
  const box = $("error");
  box.textContent = message;
  box.hidden = false;
  box.scrollIntoView({ block: "nearest" });
}

function clearError() {
  $("error").hidden = true;
  $("error").textContent = "";
}

function showNotice(message) {
  $("notice").textContent = message;
  $("notice").hidden = !message;
}

function fmt(value, digits = 3) {
  return value === null || value === undefined ? "-" : Number(value).toFixed(digits);
}

// ---------------------------------------------------------------- input

function parseLife(text) {
  const parts = text.split(/[\s,;]+/).filter(Boolean);
  if (!parts.length) throw new Error("Enter the cutter life values (or load a TBM's latest state).");
  return parts.map((p, i) => {
    const v = Number(p);
    if (!Number.isFinite(v)) throw new Error(`Cutter ${i}: "${p}" is not a number.`);
    if (v < 0 || v > 1) throw new Error(`Cutter ${i}: life ${p} is outside 0 to 1.`);
    return v;
  });
}

function parseIndices(text, n) {
  const parts = text.split(/[\s,;]+/).filter(Boolean);
  const seen = new Set();
  return parts.map((p) => {
    const v = Number(p);
    if (!Number.isInteger(v) || v < 0 || v >= n) {
      throw new Error(`Blocky-broken cutters: "${p}" is not a cutter index from 0 to ${n - 1}.`);
    }
    if (seen.has(v)) throw new Error(`Blocky-broken cutters: cutter ${v} is listed twice.`);
    seen.add(v);
    return v;
  });
}

function selectedModel() {
  return models.get($("model").value) || null;
}

function updateCount() {
  const model = selectedModel();
  const parts = $("cutter-life").value.split(/[\s,;]+/).filter(Boolean);
  const want = model ? ` of ${model.n_cutters} for ${model.id}` : "";
  $("life-count").textContent = parts.length ? `${parts.length} values${want}` : "";
}

// ---------------------------------------------------------------- plan

function targetsOf(n, replace, moves) {
  const t = new Array(n).fill(-1);
  for (const i of replace) t[i] = i;
  for (const m of moves) t[m.from] = m.to;
  return t;
}

function planOf(targets) {
  const replace = [];
  const move = [];
  targets.forEach((t, i) => {
    if (t === i) replace.push(i);
    else if (t >= 0) move.push({ from: i, to: t });
  });
  return { replace, move };
}

const same = (a, b) => a.length === b.length && a.every((v, i) => v === b[i]);

function describePlan(targets) {
  const items = [];
  targets.forEach((t, i) => {
    if (t === i) items.push(`Replace cutter ${i}`);
    else if (t >= 0) items.push(`Move cutter ${i} to position ${t}, new cutter at ${i}`);
  });
  return items;
}

// ---------------------------------------------------------------- drawing

function redraw() {
  if (!state.geometry) return;
  const showAfter = state.showAfter && state.after;
  drawCutterhead($("cutterhead"), {
    geometry: state.geometry,
    life: showAfter ? state.after : state.life,
    blocky: showAfter ? [] : state.blocky,
    targets: state.targets,
    selected: state.selected,
    showPlan: !showAfter,
    onSelect: selectCutter,
  });
  $("show-now").setAttribute("aria-pressed", String(!showAfter));
  $("show-after").setAttribute("aria-pressed", String(Boolean(showAfter)));

  const list = $("plan-list");
  list.replaceChildren();
  const items = describePlan(state.targets);
  for (const text of items.length ? items : ["Do nothing this stroke"]) {
    const li = document.createElement("li");
    li.textContent = text;
    list.appendChild(li);
  }
  const edited = !same(state.targets, state.modelTargets);
  $("accept-btn").disabled = edited;
  $("modified-btn").disabled = !edited;
  const whose = state.advisedBy;
  $("feedback-hint").textContent = edited
    ? `Your plan differs from the ${whose}'s: submit it, or go back to the ${whose}'s plan to accept.`
    : "Change the plan on the drawing to submit your own.";
  renderPanel();
}

function renderPanel() {
  const i = state.selected;
  const body = $("cutter-panel-body");
  if (i < 0) {
    body.hidden = true;
    $("cutter-panel-hint").hidden = false;
    return;
  }
  body.hidden = false;
  $("cutter-panel-hint").hidden = true;
  const p = state.geometry.positions[i];
  const t = state.targets[i];
  const now = t === -1 ? "leave" : t === i ? "replace" : `move to ${t}`;
  $("cutter-panel-title").textContent =
    `Cutter ${i} (r = ${p.radius.toFixed(2)} m, life ${state.life[i].toFixed(2)}): ${now}`;
  const select = $("move-target");
  select.replaceChildren();
  for (let j = i - 1; j >= 0; j--) {
    const option = document.createElement("option");
    option.value = String(j);
    option.textContent = `${j} (life ${state.life[j].toFixed(2)})`;
    if (t === j) option.selected = true;
    select.appendChild(option);
  }
  select.disabled = i === 0;
  body.querySelector('[data-action="move"]').disabled = i === 0;
}

function selectCutter(i) {
  state.selected = state.selected === i ? -1 : i;
  redraw();
  if (state.selected >= 0) $("cutter-panel").scrollIntoView({ block: "nearest" });
}

function setTarget(i, target) {
  if (state.targets[i] === target) return;
  state.targets = state.targets.slice();
  state.targets[i] = target;
  redraw();
  whatIf();
}

function setPlan(targets) {
  state.targets = targets.slice();
  state.selected = -1;
  redraw();
  whatIf();
}

// ---------------------------------------------------------------- API

function showScores(result) {
  $("reward-whatif").textContent = fmt(result.estimated_reward);
  $("good-after").textContent = `${result.good_cutters_after} of ${state.life.length}`;
  const warnings = $("warnings");
  warnings.replaceChildren();
  const all = [...result.warnings];
  if (state.rec && same(state.targets, state.modelTargets)) {
    for (const w of state.rec.warnings) if (!all.includes(w)) all.push(w);
  }
  for (const w of all.length ? all : ["none"]) {
    const li = document.createElement("li");
    li.textContent = w;
    if (w === "none") li.className = "muted";
    warnings.appendChild(li);
  }
}

async function whatIf() {
  const seq = ++state.evalSeq;
  $("reward-whatif").textContent = "...";
  $("whatif-error").hidden = true;
  const plan = planOf(state.targets);
  try {
    const result = await request("POST", "/evaluate", {
      cutter_life: state.life,
      blocky_broken: state.blocky,
      model: state.model.id,
      ...plan,
    });
    if (seq !== state.evalSeq) return; // a newer change is on its way
    state.after = result.cutter_life_after;
    showScores(result);
    if (state.showAfter) redraw();
  } catch (err) {
    if (seq !== state.evalSeq) return;
    $("reward-whatif").textContent = "-";
    $("whatif-error").textContent = err.message;
    $("whatif-error").hidden = false;
  }
}

function showRecommendation(rec, model, life, blocky) {
  state.rec = rec;
  // A recommendation has one decision; a later one names the one it corrects (POST /feedback).
  state.decisionId = rec.feedback && rec.feedback.length ? rec.feedback[rec.feedback.length - 1].id : null;
  state.model = model;
  state.geometry = layout(model.n_cutters, model.diameter, model.track_spacing);
  state.life = life;
  state.blocky = blocky;
  state.modelTargets = targetsOf(life.length, rec.replace, rec.move);
  state.ruleTargets = targetsOf(life.length, rec.baseline.replace, rec.baseline.move);
  state.targets = state.modelTargets.slice();
  state.selected = -1;
  state.after = rec.cutter_life_after || null;
  state.showAfter = false;
  // With the planner at an entry the answer's plan is the planner's, not the model's (unless
  // the planner lost to the model on held-out episodes: then the model's advice stands).
  state.advisedBy = plannersPlanShown(rec, state.modelTargets) ? "planner" : "model";
  $("advised-label").textContent = `${capitalized(state.advisedBy)}'s plan`;
  $("accept-btn").textContent = `Accept ${state.advisedBy}'s plan`;
  $("reset-plan-btn").textContent = `${capitalized(state.advisedBy)}'s plan`;
  $("values-label").textContent = `Critic's values: ${state.advisedBy} / rule / nothing`;
  $("downtime-label").textContent = `Stop: ${state.advisedBy}'s plan / rule's plan`;

  const when = new Date(rec.created_at).toLocaleString();
  const where = rec.tbm_id ? `TBM ${rec.tbm_id}` : "no TBM id";
  const stroke = rec.stroke !== null && rec.stroke !== undefined ? `, stroke ${rec.stroke}` : "";
  $("rec-meta").textContent = `${model.id} (${model.algorithm}), ${where}${stroke}, ${when}`;
  $("reward-model").textContent = fmt(rec.estimated_reward);
  $("reward-nothing").textContent = fmt(rec.do_nothing_reward);
  $("reward-rule").textContent = fmt(rec.baseline.estimated_reward);
  $("rule-name").textContent = rec.baseline.policy ? `(${rec.baseline.policy})` : "";
  $("q-value").textContent = rec.q_value === null ? "no critic" : fmt(rec.q_value);
  // Plans compared by the trained critic's values: the discounted return of each plan here.
  const values = rec.values || null;
  $("values-row").hidden = !values;
  $("plan-values").textContent = values
    ? `${fmt(values.model)} / ${fmt(values.baseline)} / ${fmt(values.do_nothing)}` +
      (values.value_margin < 1e8 ? ` (the rule's plan is advised when it leads by over ${values.value_margin})` : "")
    : "";
  const stop = (plan) => (typeof plan.downtime_minutes === "number"
    ? `${plan.cutters_changed} cutters, ${(plan.downtime_minutes / 60).toFixed(2)} h`
    : `${plan.cutters_changed} cutters`);
  const priced = typeof rec.cutters_changed === "number";
  $("downtime-row").hidden = !priced;
  $("downtime").textContent = priced ? `${stop(rec)} / ${stop(rec.baseline)}` : "";
  const advisesRule = rec.recommended_source === "baseline";
  $("advice-note").hidden = !advisesRule;
  const planned = Boolean(rec.planner && rec.planner.entry);
  $("advice-note").textContent = !advisesRule
    ? ""
    : planned
      ? "The service advises the rule-based plan here (the planner's plan is unsafe, or the planner scored below the rule on held-out episodes): see the warnings."
      : "The service advises the rule-based plan here (the model's plan is unsafe or scores below it): see the warnings.";
  showHeldOut(model);
  showPlanner(rec);
  $("feedback-status").hidden = true;
  $("result").hidden = false;
  redraw();
  whatIf();
}

// One stroke's reward says little about a whole drive: what the model scored against the best
// rule on held-out episodes (its manifest's evaluation) is shown next to it.
function showHeldOut(model) {
  const line = $("heldout");
  const held = model.evaluation;
  line.classList.remove("warn");
  if (!held || typeof held.mean !== "number" || typeof held.model_mean !== "number") {
    line.textContent =
      "This model has no held-out evaluation in its manifest (python -m trainer evaluate --write-manifest).";
    return;
  }
  const interval =
    typeof held.ci95_low === "number" && typeof held.ci95_high === "number"
      ? ` [${held.ci95_low.toFixed(2)}, ${held.ci95_high.toFixed(2)}]`
      : "";
  const signed = (held.mean >= 0 ? "+" : "") + held.mean.toFixed(2);
  const rule = typeof held.rule_mean === "number" ? `, ${held.rule} ${held.rule_mean.toFixed(2)}` : "";
  let text =
    `Held-out test, ${held.episodes} episodes of ${held.strokes_per_episode} strokes: ` +
    `this model ${held.model_mean.toFixed(2)}${rule} per episode; ` +
    `model minus rule ${signed}${interval}.`;
  if (typeof held.ci95_high === "number" && held.ci95_high < 0) {
    text += " On those episodes the rule-based policy scores more than this model.";
    line.classList.add("warn");
  }
  line.textContent = text;
}

// Whether the plan drawn (``shown``, per-cutter targets) is the planner's: the chosen
// candidate's, narrowed by moves where the planner narrows spans (an answer stored before the
// report had its plan: the candidate's).
function plannersPlanShown(rec, shown) {
  const report = rec.planner;
  if (!report || !report.entry) return false;
  let planned;
  if (Array.isArray(report.replace)) {
    planned = targetsOf(shown.length, report.replace, report.move || []);
  } else {
    const chosen = report.candidates.find((c) => c.name === report.chosen);
    if (!chosen) return false;
    planned = targetsOf(shown.length, chosen.replace, []);
  }
  return same(planned, shown);
}

// The moves that narrow the planner's span, in words ("" where there are none).
function narrowingWords(report) {
  if (!report.narrowed || !(report.move || []).length) return "";
  const moves = report.move.map((m) => `${m.from} to ${m.to}`).join(", ");
  const count = report.move.length;
  return (
    ` It narrows the entry's span by moving ${count} used cutter${count === 1 ? "" : "s"} ` +
    `inward (${moves}) instead of renewing the inner position${count === 1 ? "" : "s"}.`
  );
}

function capitalized(word) {
  return word.charAt(0).toUpperCase() + word.slice(1);
}

function signedInterval(paired) {
  const sign = (v) => (v >= 0 ? "+" : "") + v.toFixed(2);
  const interval =
    typeof paired.ci95_low === "number" && typeof paired.ci95_high === "number"
      ? ` [${sign(paired.ci95_low)}, ${sign(paired.ci95_high)}]`
      : "";
  return `${sign(paired.mean)}${interval}`;
}

// What the rollout planner did for this answer (`"planner": "rollout"`), and how it did with
// this model on held-out episodes (planner_evaluation.json): the service advises by the latter.
function showPlanner(rec) {
  const note = $("planner-note");
  const report = rec.planner || null;
  note.classList.remove("warn");
  note.hidden = !report;
  if (!report) {
    note.textContent = "";
    return;
  }
  let text;
  if (!report.entry) {
    text = "Rollout planner: no cutter is at 0, so there is no entry to plan and the model's plan stands.";
  } else {
    const chosen = report.overrules_rule
      ? `chose "${report.chosen}" over the rule's own plan`
      : "kept the rule's own plan";
    const settings = report.settings || {};
    text =
      `Rollout planner: ${chosen}, of ${report.candidates.length} candidate plans scored on ` +
      `${settings.futures} sampled futures of ${settings.horizon} strokes ` +
      `(${Math.round(report.seconds * 1000)} ms` +
      (typeof report.strokes_left === "number"
        ? `; ${report.strokes_left} stroke${report.strokes_left === 1 ? "" : "s"} left to breakthrough`
        : "") +
      ")." +
      narrowingWords(report);
    if (state.advisedBy !== "planner") {
      text += " The plan shown is the model's, not the planner's: see the warnings.";
    }
  }
  const held = report.held_out;
  if (held) {
    text +=
      ` With this model on ${held.episodes} held-out episodes, per episode: planner minus best ` +
      `rule ${signedInterval(held.planner_minus_rule)}, planner minus model ` +
      `${signedInterval(held.planner_minus_model)}.`;
    if (held.planner_minus_rule.mean < 0 || held.planner_minus_model.mean < 0) {
      note.classList.add("warn");
    }
  } else {
    text +=
      " It has not been measured with this model on held-out episodes " +
      `(python -m trainer evaluate-planner ${rec.model.id} --write).`;
    note.classList.add("warn");
  }
  note.textContent = text;
}

// An optional whole-number field: null when empty, its value when a whole number of at least
// ``least``; otherwise an error in words naming the field.
function optionalWholeNumber(id, least, label) {
  const text = $(id).value.trim();
  if (!text) return null;
  const value = Number(text);
  if (!Number.isInteger(value) || value < least) {
    throw new Error(`${label} "${text}" is not a whole number of ${least} or more.`);
  }
  return value;
}

async function recommend(ev) {
  ev.preventDefault();
  clearError();
  showNotice("");
  const model = selectedModel();
  if (!model) {
    showError("No model is loaded, so there is nothing to recommend with.");
    return;
  }
  let life;
  let blocky;
  try {
    life = parseLife($("cutter-life").value);
    if (life.length !== model.n_cutters) {
      throw new Error(
        `Model ${model.id} has ${model.n_cutters} cutters, but ${life.length} life values were entered.`,
      );
    }
    blocky = parseIndices($("blocky-broken").value, model.n_cutters);
  } catch (err) {
    showError(err.message);
    return;
  }
  const body = { cutter_life: life, blocky_broken: blocky, model: model.id };
  if ($("use-planner").checked) body.planner = "rollout";
  try {
    // Read by the planner only: near breakthrough it renews no cutter for strokes never bored.
    const left = optionalWholeNumber("strokes-left", 1, "Strokes left");
    if (left !== null) body.strokes_left = left;
    const tbm = $("tbm-id").value.trim();
    if (tbm) body.tbm_id = tbm;
    const stroke = optionalWholeNumber("stroke", 0, "Stroke");
    if (stroke !== null) body.stroke = stroke;
  } catch (err) {
    showError(err.message);
    return;
  }
  const button = $("recommend-btn");
  button.disabled = true;
  try {
    const rec = await keyedRequest("POST", "/recommend", body);
    showRecommendation(rec, model, life, blocky);
  } catch (err) {
    showError(err instanceof ApiError ? err.message : `Unexpected problem: ${err.message}`);
  } finally {
    button.disabled = false;
  }
}

async function loadLatest() {
  clearError();
  const tbm = $("tbm-id").value.trim();
  if (!tbm) {
    showError("Enter or pick a TBM id to load its latest state.");
    return;
  }
  try {
    // The stored recommendation carries its feedback (names, comments): keyed like feedback.
    const rec = await keyedRequest("GET", `/history/latest?tbm_id=${encodeURIComponent(tbm)}`);
    $("cutter-life").value = rec.cutter_life.map((v) => Number(v.toFixed(4))).join(", ");
    $("blocky-broken").value = rec.blocky_broken.join(", ");
    $("stroke").value = rec.stroke ?? "";
    updateCount();
    const model = models.get(rec.model_id);
    if (!model) {
      showNotice(
        `Loaded TBM ${tbm}'s state; the model that advised it (${rec.model_id}) is no longer loaded: press Recommend for a new plan.`,
      );
      return;
    }
    $("model").value = model.id;
    // Show the stored recommendation itself, so feedback refers to what the machine was told.
    showRecommendation(
      {
        ...rec,
        model: { id: rec.model_id, algorithm: rec.algorithm },
        baseline: rec.baseline,
        recommended_source: rec.baseline.recommended_source || "model",
      },
      model,
      rec.cutter_life,
      rec.blocky_broken,
    );
    const given = rec.feedback.length
      ? ` Feedback already given: ${rec.feedback.map((f) => f.decision).join(", ")}; a new decision corrects the last.`
      : "";
    showNotice(`Showing TBM ${tbm}'s latest recommendation (${rec.recommendation_id.slice(0, 8)}).${given}`);
  } catch (err) {
    showError(err.message);
  }
}

function askKey() {
  const dialog = $("key-dialog");
  const input = $("key-dialog-input");
  input.value = "";
  return new Promise((resolve) => {
    dialog.addEventListener(
      "close",
      () => resolve(dialog.returnValue === "ok" && input.value ? input.value : null),
      { once: true },
    );
    dialog.showModal();
  });
}

// With a key configured the service wants one to recommend, to record feedback and to show a
// machine's latest state: the page asks once, keeps it for this tab (sessionStorage) and asks
// again only when the service refuses it.
async function keyedRequest(method, path, body) {
  const keyField = $("api-key");
  if (keyField && keyField.value) storeKey(keyField.value);
  const ask = async (refused) => {
    const key = await askKey();
    if (!key) {
      throw refused || new ApiError("Not sent: this service needs an API key.", 401);
    }
    storeKey(key);
    if (keyField) keyField.value = key;
  };
  if (pageData.api_key_required && !storedKey()) await ask(null);
  try {
    return await request(method, path, body, { withKey: true });
  } catch (err) {
    if (!(err instanceof ApiError) || err.status !== 401 || !pageData.api_key_required) throw err;
    storeKey("");
    await ask(err);
    return request(method, path, body, { withKey: true });
  }
}

async function sendFeedback(decision) {
  clearError();
  if (!state.rec) return;
  const body = { recommendation_id: state.rec.recommendation_id, decision };
  if (decision === "modified") body.performed = planOf(state.targets);
  if (state.decisionId !== null) body.corrects = state.decisionId;
  const operator = $("operator").value.trim();
  const comment = $("feedback-comment").value.trim();
  if (operator) body.operator = operator;
  if (comment) body.comment = comment;
  const buttons = ["accept-btn", "reject-btn", "modified-btn"].map($);
  buttons.forEach((b) => { b.dataset.wasDisabled = String(b.disabled); b.disabled = true; });
  try {
    const saved = await keyedRequest("POST", "/feedback", body);
    const words = { accepted: "accepted", rejected: "rejected", modified: "your plan submitted" };
    const status = $("feedback-status");
    state.decisionId = saved.id;
    const correcting = saved.corrects ? `, correcting #${saved.corrects}` : "";
    status.textContent =
      `Feedback recorded (#${saved.id}${correcting}): ${words[saved.decision]} for recommendation ` +
      `${saved.recommendation_id.slice(0, 8)}${saved.tbm_id ? ` on TBM ${saved.tbm_id}` : ""}.`;
    status.hidden = false;
    $("feedback-comment").value = "";
  } catch (err) {
    showError(`Feedback not recorded. ${err.message}`);
  } finally {
    buttons.forEach((b) => { b.disabled = b.dataset.wasDisabled === "true"; });
  }
}

// ---------------------------------------------------------------- wiring

$("state-form").addEventListener("submit", recommend);
$("cutter-life").addEventListener("input", updateCount);
$("model").addEventListener("change", updateCount);
// A TBM the fleet file maps is answered by its own model: the page picks it from the id.
function pickModelForTbm() {
  const tbm = $("tbm-id").value.trim();
  const mapped = (pageData.fleet || {})[tbm];
  const note = $("fleet-note");
  if (mapped && models.has(mapped)) {
    $("model").value = mapped;
    note.textContent = `TBM ${tbm} is served by model ${mapped} (TBM_FLEET).`;
    note.hidden = false;
    updateCount();
  } else {
    note.hidden = true;
  }
}
$("tbm-id").addEventListener("input", pickModelForTbm);
$("tbm-id").addEventListener("change", pickModelForTbm);
$("load-latest-btn").addEventListener("click", loadLatest);
$("fill-new-btn").addEventListener("click", () => {
  const model = selectedModel();
  if (!model) return;
  $("cutter-life").value = new Array(model.n_cutters).fill("1").join(", ");
  updateCount();
});
$("show-now").addEventListener("click", () => { state.showAfter = false; redraw(); });
$("show-after").addEventListener("click", () => { state.showAfter = true; redraw(); });
$("reset-plan-btn").addEventListener("click", () => setPlan(state.modelTargets));
$("rule-plan-btn").addEventListener("click", () => setPlan(state.ruleTargets));
$("clear-plan-btn").addEventListener("click", () => setPlan(new Array(state.life.length).fill(-1)));
$("cutter-panel-body").addEventListener("click", (ev) => {
  const button = ev.target.closest("button[data-action]");
  if (!button || state.selected < 0) return;
  const i = state.selected;
  const action = button.dataset.action;
  if (action === "leave") setTarget(i, -1);
  else if (action === "replace") setTarget(i, i);
  else if (action === "move" && $("move-target").value !== "") setTarget(i, Number($("move-target").value));
});
$("accept-btn").addEventListener("click", () => sendFeedback("accepted"));
$("reject-btn").addEventListener("click", () => sendFeedback("rejected"));
$("modified-btn").addEventListener("click", () => sendFeedback("modified"));
const keyField = $("api-key");
if (keyField) keyField.value = storedKey();
updateCount();
document.body.dataset.ready = "true";
