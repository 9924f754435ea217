// piezo-hil console: the page. Talks to the console server over one WebSocket (see
// piezo_hil/apps/web/page.py for the messages and scope.py for the binary frames).
"use strict";

const SIGNALS = ["reference_um", "shaped_um", "voltage_v", "deflection_um"];
const COLORS = ["#1f77b4", "#9467bd", "#d62728", "#2ca02c"];
const KIND = { reset: 1, append: 2, trigger: 3, zoom: 4, xy: 5 };
const $ = (id) => document.getElementById(id);

const S = {
  ws: null, rig: null, nextId: 1, pending: new Map(), paused: false, trigger: false, frozen: false,
  fs: 20000, spc: 1, cols: [], series: SIGNALS.map(() => ({ lo: [], hi: [] })), end: 0,
  dirty: false, plot: null, frames: 0, drawnSample: -1, zooming: false, lastGaps: -1, status: null, gapUntil: 0,
  triggerFrame: null, xy: null,
};

// ------------------------------------------------------------------ plot

function windowS() { return parseFloat($("window").value); }

function plotWidth() { return Math.max(300, $("scope-wrap").clientWidth - 2); }

function makePlot() {
  const series = [{ label: "t (s)", value: (u, v) => (v == null ? "-" : v.toFixed(5)) }];
  const bands = [];
  SIGNALS.forEach((name, i) => {
    const scale = name === "voltage_v" ? "V" : "um";
    series.push({ label: name + " max", stroke: COLORS[i], scale, width: 1, spanGaps: false });
    series.push({ label: name + " min", stroke: COLORS[i], scale, width: 1, spanGaps: false });
    bands.push({ series: [1 + 2 * i, 2 + 2 * i], fill: COLORS[i] + "33" });
  });
  const opts = {
    width: plotWidth(), height: 380, series, bands,
    scales: { x: { time: false }, um: { auto: true }, V: { auto: true } },
    axes: [{ label: "t (s, daemon sample clock)" }, { scale: "um", label: "um" },
           { scale: "V", label: "V", side: 1, grid: { show: false } }],
    cursor: { drag: { x: true, y: false, setScale: true } },
    legend: { show: false },
    hooks: { setScale: [(u, key) => { if (key === "x") onZoom(u); }] },
  };
  S.plot = new uPlot(opts, emptyData(), $("scope"));
  $("legend").replaceChildren(...SIGNALS.map((name, i) => {
    const span = document.createElement("span");
    span.innerHTML = `<i style="background:${COLORS[i]}"></i>`;
    span.append(name + (name === "voltage_v" ? " (right axis)" : ""));
    return span;
  }));
  $("scope").addEventListener("dblclick", () => { if (S.paused) { S.dirty = true; } });
}

function emptyData() { return [[], [], [], [], [], [], [], [], []]; }

function plotData() {
  const x = S.cols.map((c) => (c * S.spc) / S.fs);
  const d = [x];
  S.series.forEach((s) => { d.push(s.hi); d.push(s.lo); });
  return d;
}

function onZoom(u) {
  if (!S.paused || S.zooming || !S.ws) return;
  const min = u.scales.x.min, max = u.scales.x.max;
  if (min == null || max == null || !S.cols.length) return;
  const first = (S.cols[0] * S.spc) / S.fs, last = ((S.cols[S.cols.length - 1] + 1) * S.spc) / S.fs;
  if (min <= first && max >= last) return;  // the whole trace: nothing finer to ask for
  send({ type: "zoom", from: Math.floor(min * S.fs), to: Math.ceil(max * S.fs) + 1, width: plotWidth() });
}

function draw() {
  requestAnimationFrame(draw);
  if (!S.dirty || !S.plot) return;
  S.dirty = false;
  S.zooming = true;
  S.plot.setData(plotData(), true);
  S.zooming = false;
  if (S.cols.length && !S.paused && !S.frozen) {
    S.drawnSample = S.end - 1;
    $("sample").textContent = String(S.drawnSample);
    send({ type: "drawn", sample: S.drawnSample });
  }
}

// ------------------------------------------------------------------ frames

function toList(f32) {
  const out = new Array(f32.length);
  for (let i = 0; i < f32.length; i++) out[i] = Number.isNaN(f32[i]) ? null : f32[i];
  return out;
}

function parseFrame(buf) {
  const h = new Float64Array(buf, 0, 8);
  const f = { kind: h[0], firstCol: h[1], spc: h[2], n: h[3], end: h[4], fs: h[5], firstSample: h[6], extra: h[7] };
  const body = new Float32Array(buf, 64);
  if (f.kind === KIND.xy) {
    f.x = body.subarray(0, f.n); f.y = body.subarray(f.n, 2 * f.n);
  } else {
    f.series = SIGNALS.map((_, i) => ({ lo: toList(body.subarray(2 * i * f.n, (2 * i + 1) * f.n)),
                                        hi: toList(body.subarray((2 * i + 1) * f.n, (2 * i + 2) * f.n)) }));
  }
  return f;
}

function replaceWith(f) {
  S.spc = f.spc; S.fs = f.fs; S.end = f.end;
  S.cols = Array.from({ length: f.n }, (_, i) => f.firstCol + i);
  S.series = f.series.map((s) => ({ lo: s.lo.slice(), hi: s.hi.slice() }));
}

function onFrame(buf) {
  const f = parseFrame(buf);
  S.frames++;
  if (f.kind === KIND.xy) { S.xy = f; drawXY(); return; }
  if (f.kind === KIND.trigger) {
    if (!S.trigger) return;
    S.frozen = true; S.triggerFrame = f; replaceWith(f); S.dirty = true;
    $("sample").textContent = String(f.extra);
    return;
  }
  if (f.kind === KIND.zoom) { if (S.paused) { replaceWith(f); S.dirty = true; } return; }
  if (S.paused || S.frozen) return;
  if (f.kind === KIND.reset || f.spc !== S.spc) { replaceWith(f); S.dirty = true; return; }
  // append: drop the columns this frame re-sends (the partial newest one), add, trim to the window
  let k = S.cols.length;
  while (k > 0 && S.cols[k - 1] >= f.firstCol) k--;
  S.cols.length = k;
  S.series.forEach((s) => { s.lo.length = k; s.hi.length = k; });
  for (let i = 0; i < f.n; i++) S.cols.push(f.firstCol + i);
  S.series.forEach((s, j) => { s.lo.push(...f.series[j].lo); s.hi.push(...f.series[j].hi); });
  const keep = Math.ceil((windowS() * f.fs) / f.spc);
  if (S.cols.length > keep) {
    const drop = S.cols.length - keep;
    S.cols.splice(0, drop);
    S.series.forEach((s) => { s.lo.splice(0, drop); s.hi.splice(0, drop); });
  }
  S.end = f.end; S.fs = f.fs; S.dirty = true;
}

function drawXY() {
  const c = $("xy"), g = c.getContext("2d"), f = S.xy;
  g.clearRect(0, 0, c.width, c.height);
  if (!f || !f.n) return;
  let x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity;
  for (let i = 0; i < f.n; i++) {
    const x = f.x[i], y = f.y[i];
    if (Number.isFinite(x) && Number.isFinite(y)) {
      x0 = Math.min(x0, x); x1 = Math.max(x1, x); y0 = Math.min(y0, y); y1 = Math.max(y1, y);
    }
  }
  if (!Number.isFinite(x0)) return;
  const pad = 30, w = c.width - 2 * pad, h = c.height - 2 * pad;
  const sx = (x) => pad + ((x - x0) / (x1 - x0 || 1)) * w, sy = (y) => c.height - pad - ((y - y0) / (y1 - y0 || 1)) * h;
  g.strokeStyle = "#999"; g.strokeRect(pad, pad, w, h);
  g.fillStyle = "#555"; g.font = "11px sans-serif";
  g.fillText(`reference ${x0.toFixed(2)} .. ${x1.toFixed(2)} um`, pad, c.height - 8);
  g.fillText(`deflection ${y0.toFixed(2)} .. ${y1.toFixed(2)} um`, pad, 14);
  g.strokeStyle = COLORS[3]; g.beginPath();
  let pen = false;
  for (let i = 0; i < f.n; i++) {
    const x = f.x[i], y = f.y[i];
    if (!Number.isFinite(x) || !Number.isFinite(y)) { pen = false; continue; }
    if (pen) g.lineTo(sx(x), sy(y)); else g.moveTo(sx(x), sy(y));
    pen = true;
  }
  g.stroke();
}

// ------------------------------------------------------------------ messages

function send(obj) {
  if (S.ws && S.ws.readyState === WebSocket.OPEN) { S.ws.send(JSON.stringify(obj)); return true; }
  return false;
}

function command(cmd) {
  const id = S.nextId++;
  S.pending.set(id, cmd);
  if (!send({ type: "command", id, command: cmd })) {
    S.pending.delete(id);
    showReply(cmd.type, { ok: false, error: "not connected to the console server (reconnecting)" });
  }
}

function showReply(type, reply) {
  const el = $("reply");
  let text;
  if (reply.ok) {
    const extra = ["state", "run", "shaper", "end_sample"].filter((k) => reply[k] !== undefined)
      .map((k) => `${k}=${typeof reply[k] === "object" && reply[k] ? (reply[k].name || reply[k].path || JSON.stringify(reply[k])) : reply[k]}`);
    text = `${type}: ok (sample ${reply.sample})${extra.length ? " " + extra.join(" ") : ""}`;
  } else {
    text = `${type}: refused: ${reply.error}`;
  }
  el.textContent = text;
  el.className = "reply " + (reply.ok ? "ok" : "refused");
  const li = document.createElement("li");
  li.textContent = new Date().toLocaleTimeString() + "  " + text;
  if (!reply.ok) li.className = "refused";
  const list = $("replies");
  list.prepend(li);
  while (list.children.length > 50) list.lastChild.remove();
}

function onMessage(msg) {
  if (msg.type === "hello") {
    const sel = $("shaper");
    if (!sel.options.length) msg.shapers.forEach((n) => sel.add(new Option(n, n)));
    $("who").textContent = msg.user ? `as ${msg.user}` : "";
  } else if (msg.type === "status") {
    showStatus(msg);
  } else if (msg.type === "reply") {
    S.pending.delete(msg.id);
    showReply(msg.command, msg.reply);
  } else if (msg.type === "trigger") {
    showMetrics(msg);
  } else if (msg.type === "error") {
    banner(msg.error, true);
    if (msg.login_required) showLogin();
  }
}

function fmt(x, d = 1) { return x == null ? "-" : Number(x).toFixed(d); }

function showStatus(msg) {
  const st = msg.status, tel = msg.telemetry;
  if (msg.stale) {
    banner(st ? `no status from the daemon for ${fmt(msg.status_age_s, 1)} s: is it still running?`
              : "waiting for the daemon's status", true);
  } else if (tel.gaps > S.lastGaps && S.lastGaps >= 0) {
    const g = tel.last_gap;
    banner(`telemetry gap: samples ${g[0]}..${g[1] - 1} did not reach the console (${tel.gaps} gaps, ` +
           `${tel.lost_samples} samples in all; the run file has every sample)`, false);
    S.gapUntil = performance.now() + 10000;  // keep it up 10 s after the latest gap
  } else if (!(performance.now() < S.gapUntil)) {
    $("banner").hidden = true;
  }
  S.lastGaps = tel.gaps;
  if (!st) return;
  S.status = st;
  $("state").textContent = st.state + (st.ramping ? " (ramping)" : "");
  $("fault").textContent = st.fault ? `${st.fault.kind}: ${st.fault.cause} (sample ${st.fault.sample})`
    : (st.last_fault ? `none (last: ${st.last_fault.kind}: ${st.last_fault.cause})` : "none");
  const lp = st.loop || {};
  const la = lp.lateness_us || {};
  $("lateness").textContent = `p50 ${fmt(la.p50, 0)} us, p99 ${fmt(la.p99, 0)} us, worst ${fmt(lp.worst_lateness_us, 0)} us, ` +
    `late blocks ${lp.late_blocks ?? "-"}`;
  $("lost").textContent = `${lp.lost_samples ?? "-"} in the loop, overruns ${lp.overruns ?? "-"}; ` +
    `telemetry gaps at the console ${tel.gaps} (${tel.lost_samples} samples)`;
  $("run").textContent = st.run ? `${st.run.path}${st.run.label ? " (" + st.run.label + ")" : ""}` : "not recording";
  const dr = st.driver || {};
  $("driver").textContent = `${dr.name}: ${dr.ok ? "ok" : "NOT OK"}${dr.message ? " - " + dr.message : ""}`;
  const m = st.model || {};
  const prov = m.provenance ? JSON.stringify(m.provenance) : "-";
  $("model").textContent = `${m.path || "-"} (${m.operators} operators, omega_n ${fmt(m.omega_n_rad_s, 0)} rad/s, ` +
    `zeta ${fmt(m.zeta, 3)}); provenance: ${prov.length > 140 ? prov.slice(0, 140) + "..." : prov}`;
  $("model").title = prov;
  const sh = st.shaper || {};
  $("shaper-state").textContent = `${sh.name} (${sh.impulses} impulses, ${fmt((sh.duration_s || 0) * 1e3, 2)} ms); ` +
    `hysteresis compensation ${st.hysteresis_compensation ? "on" : "off"}`;
  if (document.activeElement !== $("shaper") && sh.name) $("shaper").value = sh.name;
  if (document.activeElement !== $("hyst")) $("hyst").checked = !!st.hysteresis_compensation;
  const ref = st.reference || {};
  $("reference").textContent = `${ref.kind}${ref.value_um != null ? " " + fmt(ref.value_um, 3) + " um" : ""} from sample ${ref.start_sample}`;
  $("output").textContent = `${fmt(st.output_v, 3)} V; next sample ${st.sample}`;
}

function showMetrics(m) {
  const el = $("metrics");
  el.hidden = false;
  el.textContent = m.error
    ? `step at sample ${m.sample} to ${fmt(m.target_um, 2)} um: ${m.error}`
    : `step at sample ${m.sample}: ${fmt(m.initial_um, 2)} -> ${fmt(m.final_um, 2)} um (target ${fmt(m.target_um, 2)})\n` +
      `overshoot ${fmt(m.overshoot_percent, 2)} %   settling (2 %) ${m.settling_time_s == null ? "beyond the record" : fmt(m.settling_time_s * 1e3, 2) + " ms"}` +
      `   rise ${m.rise_time_s == null ? "-" : fmt(m.rise_time_s * 1e3, 2) + " ms"}`;
  el.style.whiteSpace = "pre";
}

function banner(text, bad) {
  const b = $("banner");
  b.textContent = text; b.hidden = false;
  b.className = bad ? "bad" : "";
}

// ------------------------------------------------------------------ connection

function connect() {
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  const ws = new WebSocket(`${proto}//${location.host}/ws/${encodeURIComponent(S.rig)}`);
  ws.binaryType = "arraybuffer";
  S.ws = ws;
  ws.onopen = () => {
    $("conn").textContent = "connected"; $("conn").className = "badge ok";
    sendView();
    if (S.trigger) send({ type: "trigger", enabled: true });
  };
  ws.onmessage = (ev) => {
    if (typeof ev.data === "string") onMessage(JSON.parse(ev.data)); else onFrame(ev.data);
  };
  ws.onclose = () => {
    $("conn").textContent = "disconnected"; $("conn").className = "badge bad";
    S.ws = null;
    // the daemon may have turned out to need a login (it was down when the console started)
    fetch("/api/session").then((r) => r.json()).then((j) => {
      if (j.login_required) showLogin(); else setTimeout(connect, 1000);
    }).catch(() => setTimeout(connect, 1000));
  };
}

function sendView() { send({ type: "view", window_s: windowS(), width: plotWidth() }); }

function num(id) {
  const v = $(id).value.trim();
  return v === "" ? NaN : Number(v);
}

function finite(type, fields) {
  for (const [k, v] of Object.entries(fields)) {
    if (!Number.isFinite(v)) { showReply(type, { ok: false, error: `${k}: give a finite number` }); return false; }
  }
  return true;
}

function parseTrajectory(text, rateHz) {
  const rows = [];
  for (const line of text.split(/\r?\n/)) {
    const cells = line.trim().split(/[,;\s]+/).filter((c) => c !== "");
    if (!cells.length) continue;
    const nums = cells.map(Number);
    if (nums.some((x) => !Number.isFinite(x))) { if (!rows.length) continue; throw new Error(`not a number in line ${JSON.stringify(line)}`); }
    rows.push(nums);
  }
  if (rows.length < 2) throw new Error("a trajectory needs at least 2 points");
  if (rows[0].length >= 2) {  // time_s, position_um
    const dt = rows[1][0] - rows[0][0];
    for (let i = 2; i < rows.length; i++) {
      if (Math.abs(rows[i][0] - rows[i - 1][0] - dt) > 1e-6 * Math.max(1, Math.abs(dt)) + 1e-12)
        throw new Error(`times are not evenly spaced (row ${i + 1}); give one column of points and a rate instead`);
    }
    return { type: "trajectory", points_um: rows.map((r) => r[1]), dt_s: dt };
  }
  return { type: "trajectory", points_um: rows.map((r) => r[0]), sample_rate_hz: rateHz };
}

function wireControls() {
  $("disarm").addEventListener("click", () => command({ type: "disarm" }));
  $("arm").addEventListener("click", () => {
    const label = $("arm-label").value.trim();
    command(label ? { type: "arm", label } : { type: "arm" });
  });
  $("step-send").addEventListener("click", () => {
    const target = num("step-target");
    if (finite("step", { target_um: target })) command({ type: "step", target_um: target });
  });
  $("sine-send").addEventListener("click", () => {
    const f = { amplitude_um: num("sine-amp"), frequency_hz: num("sine-freq"), offset_um: num("sine-off"), cycles: num("sine-cycles") };
    if (finite("sine", f)) command({ type: "sine", ...f });
  });
  $("traj-send").addEventListener("click", async () => {
    const file = $("traj-file").files[0];
    if (!file) { showReply("trajectory", { ok: false, error: "choose a CSV file (one column of points in um, or time_s,position_um)" }); return; }
    try { command(parseTrajectory(await file.text(), num("traj-rate"))); }
    catch (e) { showReply("trajectory", { ok: false, error: `${file.name}: ${e.message}` }); }
  });
  $("shaper").addEventListener("change", () => command({ type: "shaper", name: $("shaper").value }));
  $("hyst").addEventListener("change", () => command({ type: "hysteresis_compensation", enabled: $("hyst").checked }));
  $("run-start").addEventListener("click", () => command({ type: "run_start", label: $("run-label").value.trim() || "run" }));
  $("run-stop").addEventListener("click", () => command({ type: "run_stop" }));
  $("runs-refresh").addEventListener("click", loadRuns);
  $("report-close").addEventListener("click", () => { $("report").hidden = true; });
  $("window").addEventListener("change", () => { S.frozen = false; sendView(); });
  $("pause").addEventListener("click", () => {
    S.paused = !S.paused;
    $("pause").textContent = S.paused ? "resume" : "pause";
    if (!S.paused) { S.frozen = false; sendView(); }
  });
  $("trigger").addEventListener("change", () => {
    S.trigger = $("trigger").checked; S.frozen = false;
    if (!S.trigger) $("metrics").hidden = true;
    send({ type: "trigger", enabled: S.trigger });
  });
  window.addEventListener("resize", () => { if (S.plot) { S.plot.setSize({ width: plotWidth(), height: 380 }); sendView(); } });
}

// ------------------------------------------------------------------ runs

const runURL = (name) => `/runs/${encodeURIComponent(S.rig)}/${encodeURIComponent(name)}`;

async function loadRuns() {
  $("runs-note").textContent = "asking the daemon...";
  let j;
  try { j = await (await fetch(`/api/runs/${encodeURIComponent(S.rig)}`)).json(); }
  catch (e) { $("runs-note").textContent = `runs: ${e}`; return; }
  const rows = j.runs.map((r) => {
    const tr = document.createElement("tr");
    const cell = (text) => { const td = document.createElement("td"); td.textContent = text; tr.append(td); return td; };
    cell(r.name); cell(r.label || "-"); cell(((r.bytes || 0) / 1e6).toFixed(2));
    const links = cell("");
    if (r.finished) {
      const rep = document.createElement("a");
      rep.href = "#"; rep.textContent = "report"; rep.dataset.testid = "run-report";
      rep.onclick = (ev) => { ev.preventDefault(); openReport(r.name); };
      const dl = document.createElement("a");
      dl.href = runURL(r.name); dl.textContent = "MCAP"; dl.download = r.name; dl.dataset.testid = "run-download";
      links.append(rep, " ", dl);
    } else {
      links.textContent = "recording";
    }
    return tr;
  });
  $("runs-body").replaceChildren(...rows);
  $("runs-note").textContent = j.error ? j.error : (rows.length ? "" : "no runs recorded yet");
}

function renderMarkdown(md, figureBase) {
  // the analyze report's own markdown: headings, pipe tables, images, paragraphs (text only, no HTML)
  const out = [];
  let table = null;
  for (const line of md.split("\n")) {
    if (line.startsWith("|")) {
      const cells = line.slice(1, line.endsWith("|") ? -1 : undefined).split("|").map((c) => c.trim());
      if (cells.every((c) => /^:?-+:?$/.test(c))) continue;
      if (!table) { table = document.createElement("table"); out.push(table); }
      const tr = table.insertRow();
      cells.forEach((c) => { const td = document.createElement(table.rows.length === 1 ? "th" : "td"); td.textContent = c.replace(/`/g, ""); tr.append(td); });
      continue;
    }
    table = null;
    const img = line.match(/^!\[([^\]]*)\]\(([^)]+)\)/);
    const h = line.match(/^(#{1,4})\s+(.*)$/);
    if (img) {
      const el = document.createElement("img");
      el.alt = img[1]; el.src = `${figureBase}/${encodeURIComponent(img[2].split("/").pop())}`;
      out.push(el);
    } else if (h) {
      const el = document.createElement(`h${h[1].length + 1}`); el.textContent = h[2]; out.push(el);
    } else if (line.trim()) {
      const el = document.createElement("p"); el.textContent = line.replace(/[`*]/g, ""); out.push(el);
    }
  }
  return out;
}

async function openReport(name) {
  $("report").hidden = false;
  $("report-title").textContent = `analyze report of ${name}`;
  $("report-body").replaceChildren(document.createTextNode("fetching the run through Zenoh and analysing it..."));
  const r = await fetch(`${runURL(name)}/report`);
  const j = await r.json();
  if (!j.ok) { $("report-body").replaceChildren(document.createTextNode(`report: ${j.error}`)); return; }
  $("report-body").replaceChildren(...renderMarkdown(j.markdown, `${runURL(name)}/report`));
  $("report").scrollIntoView();
}

// ------------------------------------------------------------------ pages

function showLogin() {
  $("login").hidden = false; $("console").hidden = true;
  $("login-form").onsubmit = async (ev) => {
    ev.preventDefault();
    $("login-error").textContent = "";
    const body = JSON.stringify({ user: $("login-user").value, password: $("login-password").value });
    $("login-password").value = "";
    const r = await fetch("/api/login", { method: "POST", headers: { "Content-Type": "application/json" }, body });
    const j = await r.json();
    if (j.ok) location.reload(); else $("login-error").textContent = j.error;
  };
}

async function showRigs() {
  $("rigs").hidden = false;
  const r = await fetch("/api/rigs");
  const j = await r.json();
  const ul = $("rig-list");
  ul.replaceChildren(...j.rigs.map((name) => {
    const li = document.createElement("li"), a = document.createElement("a");
    a.href = `/rig/${encodeURIComponent(name)}`; a.textContent = name; li.append(a); return li;
  }));
  $("rigs-note").textContent = j.error ? j.error : (j.rigs.length ? "" : "no rig alive in reach yet");
  setTimeout(showRigs, 2000);
}

async function start() {
  const session = await (await fetch("/api/session")).json();
  $("logout").hidden = !(session.login_mode && session.user);
  $("logout").onclick = async () => { await fetch("/api/logout", { method: "POST" }); location.reload(); };
  if (session.login_required) { $("disarm").hidden = true; showLogin(); return; }
  const m = location.pathname.match(/^\/rig\/([^/]+)$/);
  if (!m) { $("disarm").hidden = true; $("rig-name").textContent = "all rigs"; showRigs(); return; }
  S.rig = decodeURIComponent(m[1]);
  $("rig-name").textContent = `rig ${S.rig}`;
  document.title = `piezo-hil ${S.rig}`;
  $("console").hidden = false;
  makePlot();
  wireControls();
  connect();
  requestAnimationFrame(draw);
  loadRuns();
}

// for tests and scripts: what the scope holds now
window.piezoConsole = {
  data: () => ({ cols: S.cols.slice(), spc: S.spc, fs: S.fs, end: S.end, paused: S.paused, frozen: S.frozen,
                 series: Object.fromEntries(SIGNALS.map((n, i) => [n, { lo: S.series[i].lo.slice(), hi: S.series[i].hi.slice() }])) }),
  frames: () => S.frames,
  xy: () => (S.xy ? { first: S.xy.firstSample, end: S.xy.end, x: Array.from(S.xy.x), y: Array.from(S.xy.y) } : null),
  drawnSample: () => S.drawnSample,
  status: () => S.status,
};

document.addEventListener("DOMContentLoaded", () => { start().catch((e) => banner(`console: ${e}`, true)); });
