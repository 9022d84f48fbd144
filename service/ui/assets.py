"""The console's stylesheet and its one script, shipped in the package (served at /ui/static/)."""

CSS = """
:root { --ink: #1d232a; --muted: #6b7480; --line: #dde2e8; --accent: #1f5fa8; --bad: #b42318; }
* { box-sizing: border-box; }
body { margin: 0; font: 14px/1.45 system-ui, -apple-system, "Segoe UI", sans-serif; color: var(--ink);
       background: #f6f7f9; }
header { display: flex; align-items: center; gap: 18px; padding: 8px 18px; background: #16202c; color: #fff; }
header .brand { font-weight: 700; letter-spacing: .04em; }
header nav a { color: #cfd8e3; text-decoration: none; margin-right: 14px; }
header nav a.active, header nav a:hover { color: #fff; border-bottom: 2px solid #6aa7ff; }
header .session { margin-left: auto; color: #cfd8e3; }
header .session a { color: #fff; }
main { padding: 12px 22px 40px; }
h1 { font-size: 20px; margin: 6px 0 14px; }
h2 { font-size: 16px; margin: 22px 0 8px; }
table { border-collapse: collapse; background: #fff; margin: 6px 0 14px; }
th, td { border: 1px solid var(--line); padding: 4px 8px; text-align: left; vertical-align: top; }
th { background: #eef1f5; font-weight: 600; }
td.num, th.num { text-align: right; font-variant-numeric: tabular-nums; }
code, .mono { font-family: ui-monospace, "DejaVu Sans Mono", monospace; font-size: 12.5px; }
.muted { color: var(--muted); }
.error { background: #fdecea; border: 1px solid #f5c2bd; color: var(--bad); padding: 8px 12px;
         margin: 8px 0; }
.notice { background: #e8f1fb; border: 1px solid #b9d3f1; padding: 8px 12px; margin: 8px 0; }
.readonly { background: #f3f3f3; border: 1px dashed #bbb; padding: 8px 12px; margin: 8px 0;
            color: var(--muted); }
pre.json { background: #fff; border: 1px solid var(--line); padding: 8px; max-height: 420px; overflow: auto;
           font-size: 12px; }
form.inline { display: inline; }
form.filters, form.card, .card { background: #fff; border: 1px solid var(--line); padding: 10px 12px;
                                 margin: 8px 0; }
label { margin-right: 10px; }
input, select, button { font: inherit; padding: 3px 6px; }
input[type=number] { width: 5.5em; }
button { cursor: pointer; border: 1px solid #9aa8b8; background: #fff; border-radius: 3px; }
button.primary { background: var(--accent); color: #fff; border-color: var(--accent); }
button.danger { background: var(--bad); color: #fff; border-color: var(--bad); }
.charts, .side-by-side { display: flex; flex-wrap: wrap; gap: 14px; align-items: flex-start; }
figure.chart { margin: 0; background: #fff; border: 1px solid var(--line); padding: 6px; }
figure.chart figcaption { font-weight: 600; font-size: 13px; }
svg text.tick { font-size: 10px; fill: #555; }
svg text.axis { font-size: 11px; fill: #333; }
svg text.legend { font-size: 11px; }
.report { background: #fff; border: 1px solid var(--line); padding: 10px; flex: 1 1 420px; max-width: 640px; }
.report img { max-width: 100%; display: block; margin: 6px 0; border: 1px solid var(--line); }
.live { display: flex; gap: 18px; flex-wrap: wrap; align-items: flex-start; }
.live .world img { image-rendering: pixelated; width: 432px; border: 1px solid var(--line);
                   background: #fff; }
.bar { display: inline-block; height: 10px; background: var(--accent); vertical-align: middle; }
.bar.goal { background: #2ca02c; }
.tag { display: inline-block; padding: 0 6px; border-radius: 8px; background: #eef1f5; margin-right: 4px; }
.tag.served-task { border: 1px solid #2ca02c; }
.tag.served-interaction { background: #e3f2e1; }
.tag.alias { background: #fff4d6; border: 1px solid #f0d48a; }
.tag.deprecated { background: #fdecea; color: var(--bad); }
"""

JS = r"""
"use strict";
(function () {
  const root = document.getElementById("live");
  if (!root) return;
  const $ = (id) => document.getElementById(id);
  let episode = null, timer = null, busy = false;
  const history = [];

  function fmt(x) { return (typeof x === "number") ? x.toFixed(4) : "–"; }
  function el(tag, attrs, text) {
    const node = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) node.setAttribute(k, v);
    if (text !== undefined) node.textContent = text;
    return node;
  }
  function showError(message) {
    const box = $("live-error"); box.textContent = message; box.hidden = !message;
  }

  async function call(method, path, body) {
    const response = await fetch(path, {
      method, credentials: "same-origin",
      headers: body ? {"content-type": "application/json"} : {},
      body: body ? JSON.stringify(body) : undefined,
    });
    const text = await response.text();
    let data = null;
    try { data = text ? JSON.parse(text) : null; } catch (err) { data = null; }
    if (!response.ok) {
      const detail = data && (data.detail || data.title) ? data.detail || data.title : text;
      throw new Error(response.status + ": " + detail);
    }
    return data;
  }

  function drawSparkline() {
    const svg = $("task-weight-history");
    while (svg.firstChild) svg.removeChild(svg.firstChild);
    const w = 300, h = 60, n = history.length;
    const frame = document.createElementNS("http://www.w3.org/2000/svg", "rect");
    frame.setAttribute("x", 0); frame.setAttribute("y", 0); frame.setAttribute("width", w);
    frame.setAttribute("height", h); frame.setAttribute("fill", "#fff"); frame.setAttribute("stroke", "#ccc");
    svg.appendChild(frame);
    if (n < 1) return;
    const pts = history.map((v, i) => ((n === 1 ? w / 2 : i * (w - 8) / (n - 1) + 4).toFixed(1) + "," +
                                      (h - 4 - v * (h - 8)).toFixed(1)));
    const line = document.createElementNS("http://www.w3.org/2000/svg", "polyline");
    line.setAttribute("points", pts.join(" ")); line.setAttribute("fill", "none");
    line.setAttribute("stroke", "#1f5fa8"); line.setAttribute("stroke-width", "1.5");
    svg.appendChild(line);
  }

  function draw(state) {
    episode = state;
    $("frame").src = state.frame || "";
    $("step-count").textContent = String(state.t);
    $("status").textContent = state.done ? "episode over" : (timer ? "playing" : "paused");
    $("task-weight").textContent = fmt(state.task_weight);
    const actions = $("actions"); actions.textContent = "";
    for (const [agent, goal] of Object.entries(state.goals)) {
      const row = el("tr");
      row.appendChild(el("td", {}, agent + (agent === "agent_0" ? " (focal)" : "")));
      row.appendChild(el("td", {}, goal));
      row.appendChild(el("td", {"data-agent": agent, "class": "action"}, state.actions[agent] || "–"));
      row.appendChild(el("td", {"class": "num"}, fmt(state.rewards[agent])));
      actions.appendChild(row);
    }
    const weights = $("weights"); weights.textContent = "";
    for (const other of state.others || []) {
      const goals = Object.keys(other.goal_probs);
      for (const goal of goals) {
        const w = other.weights[goal], p = other.goal_probs[goal];
        const row = el("tr", goal === other.goal ? {"class": "true-goal"} : {});
        row.appendChild(el("td", {}, other.id));
        row.appendChild(el("td", {}, goal + (goal === other.goal ? " ✓" : "")));
        const pc = el("td", {"class": "num goal-prob", "data-other": other.id, "data-goal": goal}, fmt(p));
        row.appendChild(pc);
        const bp = el("td");
        bp.appendChild(el("span", {"class": "bar goal", "style": "width:" + (80 * p).toFixed(1) + "px"}));
        row.appendChild(bp);
        row.appendChild(el("td", {"class": "num weight", "data-other": other.id, "data-goal": goal},
                           w === undefined ? "–" : fmt(w)));
        const bw = el("td");
        bw.appendChild(el("span", {"class": "bar", "style": "width:" + (80 * (w || 0)).toFixed(1) + "px"}));
        row.appendChild(bw);
        weights.appendChild(row);
      }
    }
    $("no-others").hidden = (state.others || []).length > 0 || state.t === 0;
    const probs = $("probs"); probs.textContent = "";
    (state.probs || []).forEach((p, i) => {
      const row = el("tr");
      row.appendChild(el("td", {}, (root.dataset.actions || "").split(",")[i] || String(i)));
      row.appendChild(el("td", {"class": "num"}, fmt(p)));
      probs.appendChild(row);
    });
    if (typeof state.task_weight === "number") { history.push(state.task_weight); drawSparkline(); }
    const stepping = !!episode && !state.done;
    $("step").disabled = !stepping; $("play").disabled = !stepping || !!timer;
    $("pause").disabled = !timer; $("close").disabled = !episode;
  }

  async function step() {
    if (!episode || busy || episode.done) return;
    busy = true;
    try { draw(await call("POST", "/ui/api/episodes/" + episode.id + "/step")); showError(""); }
    catch (err) { showError(err.message); pause(); }
    finally { busy = false; }
    if (episode && episode.done) pause();
  }
  function pause() { if (timer) { clearInterval(timer); timer = null; } if (episode) draw(episode); }
  function play() {
    if (!timer) { timer = setInterval(step, Number($("interval").value) || 400); draw(episode); }
  }

  async function closeEpisode() {
    try { await call("DELETE", "/ui/api/episodes/" + episode.id); } catch (err) { /* already gone */ }
  }

  $("start").addEventListener("click", async (event) => {
    event.preventDefault();
    pause();
    if (episode) await closeEpisode();
    episode = null; history.length = 0;
    const goals = $("goals").value.trim();
    const body = {env: $("env").value, n_agents: Number($("n_agents").value), method: $("method").value,
                  seed: Number($("seed").value)};
    if (goals) body.goals = goals.split(",").map((g) => g.trim()).filter(Boolean);
    try {
      const state = await call("POST", "/ui/api/episodes", body);
      root.dataset.actions = (state.action_names || []).join(",");
      draw(state); showError("");
    } catch (err) { showError(err.message); }
  });
  $("step").addEventListener("click", step);
  $("play").addEventListener("click", play);
  $("pause").addEventListener("click", pause);
  $("close").addEventListener("click", async () => {
    pause();
    if (episode) await closeEpisode();
    episode = null; $("status").textContent = "closed";
    $("step").disabled = $("play").disabled = $("pause").disabled = $("close").disabled = true;
  });
})();
"""
