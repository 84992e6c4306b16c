// The demewalk dashboard: polls its server once a second and draws the chosen run as inline SVG.
"use strict";

const POLL_MS = 1000;
const SVG = "http://www.w3.org/2000/svg";
// matplotlib's tab20, dark shades first, as master/plots.py colours Figure 6.
const DARK = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf"];
const LIGHT = ["#aec7e8", "#ffbb78", "#98df8a", "#ff9896", "#c5b0d5", "#c49c94", "#f7b6d2", "#c7c7c7", "#dbdb8d", "#9edae5"];
const colour = (d) => (d < 10 ? DARK[d] : LIGHT[(d - 10) % 10]);

// One colour per run in the side-by-side view, in the order of their ids.
const RUN_COLOURS = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf", "#8c564b", "#e377c2"];

const state = { run: null, history: [], invasions: [], status: null, animation: 0, polls: 0, error: "", overview: [] };
window.dashboard = state; // for tests and the curious

const $ = (id) => document.getElementById(id);
const fmt = (x, digits = 2) => (x === null || x === undefined ? "-" : Number(x).toFixed(digits));

function el(tag, attrs, text) {
  const e = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
  if (text !== undefined) e.textContent = text;
  return e;
}

function setConn(kind, text, note) {
  const c = $("conn");
  c.className = `state ${kind}`;
  c.textContent = text;
  $("note").textContent = note || "";
  document.body.classList.toggle("disconnected", kind === "disconnected");
}

async function getJSON(url) {
  const r = await fetch(url, { cache: "no-store" });
  const body = await r.json();
  if (!r.ok) throw new Error(body.error || `${r.status}`);
  return body;
}

function chooseRun(list) {
  const sel = $("run");
  const ids = list.runs.map((r) => r.run_id);
  if (sel.options.length !== ids.length || ids.some((id, i) => sel.options[i].value !== id)) {
    sel.replaceChildren(...list.runs.map((r) => {
      const o = document.createElement("option");
      o.value = r.run_id;
      o.textContent = r.compatible ? r.run_id : `${r.run_id} (protocol ${r.protocol})`;
      return o;
    }));
  }
  const wanted = new URLSearchParams(location.search).get("run") || list.default_run;
  let run = state.run;
  if (run === null || !ids.includes(run)) {
    const ok = list.runs.filter((r) => r.compatible).map((r) => r.run_id);
    run = wanted && ids.includes(wanted) ? wanted : ok[0] || ids[0] || wanted || null;
  }
  if (run !== state.run) {
    state.run = run;
    state.history = [];
    state.invasions = [];
    state.status = null;
    state.animation = 0;
  }
  if (run !== null && ids.includes(run)) sel.value = run;
}

function showRun(runId) {
  const url = new URL(location.href);
  url.searchParams.set("run", runId);
  history.replaceState(null, "", url);
  state.run = null;
  poll();
}

// Every run in one table and one chart: the highest deme each has invaded against its evaluations.
function drawOverview(runs) {
  state.overview = runs;
  $("runs-panel").hidden = runs.length < 2;
  if (runs.length < 2) return;
  const colourOf = new Map(runs.map((r, i) => [r.run_id, RUN_COLOURS[i % RUN_COLOURS.length]]));
  const top = (r) => (r.climb.length ? Math.max(...r.climb.map((c) => c.deme)) : 0);
  $("runs-table").tBodies[0].replaceChildren(...runs.map((r) => {
    const tr = document.createElement("tr");
    tr.dataset.run = r.run_id;
    tr.className = r.run_id === state.run ? "chosen" : "";
    const stateText = !r.compatible ? `protocol ${r.protocol}` : r.connected ? "live" : "disconnected";
    const cells = [r.run_id, stateText, r.generation ?? "-", r.evaluations.toLocaleString("en"),
      fmt(r.evals_per_s, 2), r.workers_alive ?? "-", r.climb.length ? top(r) : "-"];
    cells.forEach((v, i) => {
      const td = document.createElement("td");
      if (i === 0) {
        td.className = "l";
        const sw = document.createElement("span");
        sw.className = "swatch";
        sw.style.background = colourOf.get(r.run_id);
        td.append(sw);
      }
      td.append(String(v));
      tr.append(td);
    });
    tr.addEventListener("click", () => showRun(r.run_id));
    return tr;
  }));
  drawClimb(runs, colourOf, top);
}

function drawClimb(runs, colourOf, top) {
  const svg = $("climb");
  const W = 560, H = 260, L = 44, R = 12, T = 10, B = 34;
  svg.setAttribute("viewBox", `0 0 ${W} ${H}`);
  const e1 = Math.max(1, ...runs.map((r) => r.evaluations));
  const d1 = Math.max(1, ...runs.map(top));
  const x = (e) => L + (e / e1) * (W - L - R);
  const y = (d) => T + (1 - d / d1) * (H - T - B);
  const nodes = [];
  for (const t of ticks(0, d1, 5).filter((t) => Number.isInteger(t))) {
    nodes.push(el("line", { x1: L, x2: W - R, y1: y(t), y2: y(t), class: "grid" }));
    nodes.push(el("text", { x: L - 5, y: y(t) + 4, "text-anchor": "end" }, `${t}`));
  }
  for (const t of ticks(0, e1, 5)) {
    nodes.push(el("text", { x: x(t), y: H - B + 15, "text-anchor": "middle" }, t.toLocaleString("en")));
  }
  nodes.push(el("line", { x1: L, x2: W - R, y1: H - B, y2: H - B, class: "axis" }));
  nodes.push(el("line", { x1: L, x2: L, y1: T, y2: H - B, class: "axis" }));
  nodes.push(el("text", { x: (L + W - R) / 2, y: H - 4, "text-anchor": "middle" }, "evaluations"));
  nodes.push(el("text", { x: 10, y: (T + H - B) / 2, "text-anchor": "middle",
    transform: `rotate(-90 10 ${(T + H - B) / 2})` }, "highest invaded deme"));
  const marks = [];
  for (const r of runs) {
    let best = 0, path = `M${x(0).toFixed(1)},${y(0).toFixed(1)}`;
    for (const c of r.climb) {
      if (c.deme <= best) continue;
      path += `H${x(c.evaluations).toFixed(1)}V${y(c.deme).toFixed(1)}`;
      best = c.deme;
      // A dot per new highest deme, so that runs whose lines overlap can still be told apart.
      marks.push(el("circle", { cx: x(c.evaluations), cy: y(c.deme), r: 3, fill: colourOf.get(r.run_id),
        class: "climb-mark", "data-run": r.run_id }));
    }
    path += `H${x(r.evaluations).toFixed(1)}`;
    nodes.push(el("path", { d: path, fill: "none", stroke: colourOf.get(r.run_id), "stroke-width": 2,
      "stroke-opacity": 0.85, class: "climb", "data-run": r.run_id, "data-top": best }));
  }
  nodes.push(...marks);
  svg.replaceChildren(...nodes);
}

async function pollOverview() {
  try {
    drawOverview((await getJSON("/api/overview")).runs);
  } catch (err) {
    state.error = String(err);
  }
}

async function poll() {
  try {
    const list = await getJSON("/api/runs");
    chooseRun(list);
    await pollOverview();
    if (state.run === null) {
      setConn("waiting", "waiting for a master", "no run has been announced on the network yet");
      return;
    }
    if (!list.runs.some((r) => r.run_id === state.run)) {
      setConn("waiting", "unknown run", `no master has announced run "${state.run}"`);
      return;
    }
    const since = state.history.length;
    const run = await getJSON(`/api/run/${encodeURIComponent(state.run)}?since=${since}`);
    if (!run.compatible) {
      setConn("foreign", `protocol ${run.protocol}`,
        `run "${run.run_id}" is served by a master of protocol version ${run.protocol}; this dashboard speaks ${list.protocol}`);
      return;
    }
    if (run.history_len < since) { // another run of that name: start its curve again
      state.history = [];
      return;
    }
    state.history.push(...run.history.filter((g) => g.generation >= state.history.length));
    state.invasions = run.invasions;
    state.status = run.status;
    state.evaluations = run.evaluations;
    if (run.connected) {
      setConn("live", "live", "");
    } else {
      const when = run.seen_at ? new Date(run.seen_at * 1000).toLocaleTimeString() : "never";
      setConn("disconnected", "disconnected", `the master of run "${run.run_id}" does not answer (last seen ${when}): ${run.error}`);
    }
    draw(run);
    state.error = "";
  } catch (err) {
    state.error = String(err);
    setConn("disconnected", "disconnected", `the dashboard server does not answer: ${err}`);
  } finally {
    state.polls += 1;
  }
}

function draw(run) {
  const st = state.status;
  if (st) {
    $("generation").textContent = st.generation;
    $("evaluations").textContent = run.evaluations.toLocaleString("en");
    $("rate").textContent = fmt(st.evals_per_s, 2);
    $("workers").textContent = st.workers_alive;
    $("inflight").textContent = st.jobs_in_flight;
    $("batch").textContent = `${st.jobs_done}/${st.jobs_total}`;
    $("highest").textContent = st.highest_deme === null ? "-" : st.highest_deme;
    drawLadder(st);
  }
  drawFigure6();
  drawWalk(run);
}

function drawLadder(st) {
  const svg = $("ladder");
  const n = Math.max(19, st.demes.length);
  const rowH = 26, top = 6, W = 520, barX = 58, barW = 170;
  svg.setAttribute("viewBox", `0 0 ${W} ${top + n * rowH + 8}`);
  const maxOcc = Math.max(1, ...st.demes.map((d) => d.occupancy));
  const byDeme = new Map(st.demes.map((d) => [d.deme, d]));
  const nodes = [];
  for (let k = n - 1; k >= 0; k--) {
    const y = top + (n - 1 - k) * rowH;
    const d = byDeme.get(k) || { deme: k, occupancy: 0, threshold: null, best: null, mean: null };
    const g = el("g", { "data-deme": k, "data-occupancy": d.occupancy, class: "rung" });
    g.append(el("text", { x: 0, y: y + 17, class: d.occupancy ? "" : "muted" }, `deme ${k}`));
    g.append(el("rect", { x: barX, y: y + 4, width: barW, height: rowH - 8, fill: "#eef0f3", rx: 3 }));
    if (d.occupancy > 0) {
      g.append(el("rect", { x: barX, y: y + 4, width: Math.max(2, (barW * d.occupancy) / maxOcc), height: rowH - 8,
        fill: colour(k), rx: 3 }));
    }
    g.append(el("text", { x: barX + 5, y: y + 17 }, d.occupancy ? `${d.occupancy}` : ""));
    const text = d.occupancy
      ? `thr ${fmt(d.threshold)}   best ${fmt(d.best)}   mean ${fmt(d.mean)}`
      : `thr ${fmt(d.threshold)}`;
    g.append(el("text", { x: barX + barW + 10, y: y + 17, class: d.occupancy ? "" : "muted" }, text));
    nodes.push(g);
  }
  if (st.highest_deme !== null && st.highest_deme !== undefined) {
    const y = top + (n - 1 - st.highest_deme) * rowH + 1;
    nodes.push(el("line", { x1: 0, x2: W, y1: y, y2: y, class: "front" }));
    nodes.push(el("text", { x: W - 2, y: y - 3, "text-anchor": "end", fill: "#c0392b" }, "front"));
  }
  svg.replaceChildren(...nodes);
}

function ticks(lo, hi, n) {
  if (hi <= lo) return [lo];
  const raw = (hi - lo) / n, mag = 10 ** Math.floor(Math.log10(raw));
  const step = [1, 2, 5, 10].map((m) => m * mag).find((s) => s >= raw);
  const out = [];
  for (let t = Math.ceil(lo / step) * step; t <= hi + 1e-9; t += step) out.push(+t.toFixed(10));
  return out;
}

function drawFigure6() {
  const svg = $("fig6");
  const W = 720, H = 380, L = 48, R = 78, T = 10, B = 34;
  svg.setAttribute("viewBox", `0 0 ${W} ${H}`);
  const gens = state.history;
  if (!gens.length) {
    svg.replaceChildren(el("text", { x: W / 2, y: H / 2, "text-anchor": "middle", class: "muted" },
      "no completed generation yet"));
    return;
  }
  const series = new Map();
  let lo = Infinity, hi = -Infinity;
  for (const g of gens) {
    for (const d of g.demes) {
      if (d.mean === null) continue;
      if (!series.has(d.deme)) series.set(d.deme, []);
      series.get(d.deme).push([g.generation, d.mean]);
      lo = Math.min(lo, d.mean); hi = Math.max(hi, d.mean);
    }
  }
  if (!Number.isFinite(lo)) { lo = 0; hi = 1; }
  if (hi - lo < 1e-9) { lo -= 0.5; hi += 0.5; }
  const g0 = gens[0].generation, g1 = Math.max(gens[gens.length - 1].generation, g0 + 1);
  const x = (g) => L + ((g - g0) / (g1 - g0)) * (W - L - R);
  const y = (v) => T + (1 - (v - lo) / (hi - lo)) * (H - T - B);
  const nodes = [];
  for (const t of ticks(lo, hi, 5)) {
    nodes.push(el("line", { x1: L, x2: W - R, y1: y(t), y2: y(t), class: "grid" }));
    nodes.push(el("text", { x: L - 5, y: y(t) + 4, "text-anchor": "end" }, `${t}`));
  }
  for (const t of ticks(g0, g1, 6).filter((t) => Number.isInteger(t))) {
    nodes.push(el("line", { x1: x(t), x2: x(t), y1: T, y2: H - B, class: "grid" }));
    nodes.push(el("text", { x: x(t), y: H - B + 15, "text-anchor": "middle" }, `${t}`));
  }
  nodes.push(el("line", { x1: L, x2: W - R, y1: H - B, y2: H - B, class: "axis" }));
  nodes.push(el("line", { x1: L, x2: L, y1: T, y2: H - B, class: "axis" }));
  nodes.push(el("text", { x: (L + W - R) / 2, y: H - 4, "text-anchor": "middle" }, "generation"));
  const demes = [...series.keys()].sort((a, b) => a - b);
  for (const d of demes) {
    const pts = series.get(d);
    let path = "", prev = null;
    for (const [g, v] of pts) {
      path += `${prev !== null && g === prev + 1 ? "L" : "M"}${x(g).toFixed(1)},${y(v).toFixed(1)}`;
      prev = g;
    }
    nodes.push(el("path", { d: path, fill: "none", stroke: colour(d), "stroke-width": 1.6, "data-deme": d,
      class: "curve" }));
    if (pts.length < 40) {
      for (const [g, v] of pts) nodes.push(el("circle", { cx: x(g), cy: y(v), r: 1.8, fill: colour(d) }));
    }
  }
  const meanAt = (d, gen) => (series.get(d) || []).find(([g]) => g === gen);
  for (const inv of state.invasions) {
    if (inv.generation < g0 || inv.generation > gens[gens.length - 1].generation) continue;
    const at = meanAt(inv.deme, inv.generation);
    nodes.push(el("circle", { cx: x(inv.generation), cy: y(at ? at[1] : Math.min(hi, Math.max(lo, inv.score))), r: 4.5,
      fill: colour(inv.deme), stroke: "#000", "stroke-width": 1, class: "invasion", "data-deme": inv.deme }));
  }
  demes.forEach((d, i) => {
    const ly = T + 8 + i * 15;
    nodes.push(el("line", { x1: W - R + 8, x2: W - R + 24, y1: ly, y2: ly, stroke: colour(d), "stroke-width": 3 }));
    nodes.push(el("text", { x: W - R + 28, y: ly + 4 }, `deme ${d}`));
  });
  const ly = T + 8 + demes.length * 15 + 4;
  nodes.push(el("circle", { cx: W - R + 16, cy: ly, r: 4.5, fill: "#fff", stroke: "#000" }));
  nodes.push(el("text", { x: W - R + 28, y: ly + 4 }, "invaded"));
  svg.replaceChildren(...nodes);
}

function drawWalk(run) {
  const img = $("walk");
  if (run.animation && run.animation.version !== state.animation) {
    state.animation = run.animation.version;
    img.src = `/api/run/${encodeURIComponent(run.run_id)}/animation.gif?v=${run.animation.version}`;
    img.hidden = false;
    $("walk-label").textContent = run.animation.label;
  } else if (!run.animation) {
    $("walk-label").textContent = run.animation_error || "no animation yet: it is drawn once a deme has a best";
  }
}

$("run").addEventListener("change", (ev) => showRun(ev.target.value));

async function loop() {
  await poll();
  setTimeout(loop, POLL_MS);
}
loop();
