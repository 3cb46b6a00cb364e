// EVLS calibration page: click the eight markers on a frozen frame, check, save.
// Plain ES2020, no build step. Coordinates: raw image px, OpenCV convention (the centre of the
// top-left pixel is (0, 0)); the canvas holds the frame at full resolution, CSS scales it.
"use strict";

const $ = (id) => document.getElementById(id);
const SVG = "http://www.w3.org/2000/svg";
const LIVE_MS = 500; // live refresh period

const S = {
  state: null,          // /api/state
  live: true,
  frameIndex: null,     // index of the frame shown while live
  snapshot: null,       // id of the frozen frame
  image: null,          // ImageBitmap shown
  suggestions: [],      // [{center:[u,v], radius}]
  markers: [],          // [{name, world:[x,y,z], click, center, refined, reason}]
  active: null,         // marker the next click goes to
  undo: [],             // stack of JSON copies of S.markers
  check: null,          // last /api/check answer (null once anything changes)
  refining: false,      // a refine request is on its way
  refineAgain: false,   // ... and the clicks changed since it was sent
  freezing: null,       // the freeze request on its way (clicks wait for it)
  token: sessionStorage.getItem("evls-token") || "",
  pointer: null,        // [u, v] under the pointer, image px
  loupeZoom: 4,
};

// ------------------------------------------------------------------ server
async function api(path, body, extraHeaders) {
  const opt = { method: body === undefined ? "GET" : "POST", headers: {} };
  if (body !== undefined) {
    opt.headers["Content-Type"] = "application/json";
    opt.body = JSON.stringify(body);
  }
  Object.assign(opt.headers, extraHeaders || {});
  const r = await fetch(path, opt);
  let data = null;
  try { data = await r.json(); } catch (e) { data = { error: `HTTP ${r.status}` }; }
  return { status: r.status, ok: r.ok, data };
}

function say(text, kind) {
  const box = $("messages");
  box.replaceChildren();
  for (const line of [].concat(text)) {
    const p = document.createElement("p");
    p.className = kind || "info";
    p.textContent = line;
    box.append(p);
  }
}

// ------------------------------------------------------------------ markers
function resetMarkers(fromState) {
  S.markers = fromState.markers.map((m) => ({
    name: m.name, world: m.world.slice(), click: null, center: null, refined: false,
    reason: null, saved: m.pixel,
  }));
  S.active = nextTodo();
}

function marker(name) { return S.markers.find((m) => m.name === name); }
function nextTodo(after) {
  const order = S.markers.map((m) => m.name);
  const start = after ? order.indexOf(after) + 1 : 0;
  for (let k = 0; k < order.length; k++) {
    const m = S.markers[(start + k) % order.length];
    if (!m.click) return m.name;
  }
  return null;
}
function pushUndo() {
  S.undo.push(JSON.stringify(S.markers));
  if (S.undo.length > 100) S.undo.shift();
}
function changed() {
  // A check is of the clicks it was made with: once they change it is stale.
  if (S.check) $("messages").replaceChildren();
  S.check = null;
  delete document.body.dataset.check;
  render();
}

function setClick(name, uv) {
  pushUndo();
  const m = marker(name);
  m.click = uv; m.center = null; m.refined = false; m.reason = null;
  S.active = nextTodo(name);
  changed();
  refine();
}

function clearMarker(name) {
  pushUndo();
  const m = marker(name);
  m.click = null; m.center = null; m.refined = false; m.reason = null;
  S.active = name;
  changed();
  refine();
}

function body(extra) {
  return Object.assign({
    snapshot: S.snapshot,
    markers: S.markers.map((m) => ({ name: m.name, world: m.world, click: m.click })),
  }, extra || {});
}

// One refine request at a time: clicks made while one is on its way are sent together, in one
// more request, when it returns (a gloved operator clicks faster than the server refines).
async function refine() {
  if (S.snapshot === null) return;
  if (S.refining) { S.refineAgain = true; return; }
  S.refining = true;
  let r;
  try {
    do {
      S.refineAgain = false;
      $("status").textContent = "refining…";
      r = await api("/api/refine", body());
    } while (S.refineAgain);
  } finally { S.refining = false; }
  if (!r.ok) { say(r.data.error, "bad"); status(); return; }
  for (const m of S.markers) { m.center = null; m.refined = false; m.reason = null; }
  for (const res of r.data.markers) {
    const m = marker(res.name);
    m.center = res.center; m.refined = res.refined; m.reason = res.reason;
  }
  const lost = r.data.markers.filter((m) => !m.center);
  if (lost.length) say(lost.map((m) => `${m.name}: no disc found near the click (${m.reason}).`), "bad");
  else $("messages").replaceChildren();
  status();
  render();
}

// ------------------------------------------------------------------ frames
async function loadLive() {
  if (!S.live) return;
  try {
    const r = await fetch("/api/frame.jpg", { cache: "no-cache" });
    if (r.ok && S.live) {
      const idx = parseInt(r.headers.get("X-Frame-Index"), 10);
      if (idx !== S.frameIndex || !S.image) {
        S.image = await createImageBitmap(await r.blob());
        S.frameIndex = idx;
        $("frame-info").textContent = `live · frame ${idx}`;
        render();
      }
    }
  } catch (e) { /* the daemon may be restarting: try again */ }
}

function freeze() {
  if (!S.freezing) S.freezing = doFreeze().finally(() => { S.freezing = null; });
  return S.freezing;
}

async function doFreeze() {
  const r = await api("/api/freeze", { frame_index: S.frameIndex });
  if (!r.ok) { say(r.data.error, "bad"); return false; }
  const img = await fetch(`/api/snapshot/${r.data.snapshot}.jpg`);
  S.image = await createImageBitmap(await img.blob());
  S.snapshot = r.data.snapshot;
  S.suggestions = r.data.suggestions;
  S.live = false;
  $("freeze").textContent = "Back to live";
  $("frame-info").textContent = `frozen · frame ${r.data.frame_index} (+${r.data.frames - 1} earlier for the check) · ${r.data.suggestions.length} discs found`;
  document.body.classList.add("frozen");
  $("hint").textContent = "Click each disc as the diagram asks; the loupe magnifies what is under the pointer (scroll to zoom). To re-click a marker, pick it in the diagram or the table.";
  render();
  if (S.markers.some((m) => m.click)) refine(); // clicks carry over to the new frame
  return true;
}

function goLive() {
  S.live = true; S.snapshot = null; S.suggestions = []; S.check = null;
  $("freeze").textContent = "Freeze frame";
  document.body.classList.remove("frozen");
  $("hint").textContent = "Live. Click a blue disc to start: the frame freezes at the first click.";
  loadLive();
}

// ------------------------------------------------------------------ drawing
function imageScale() {
  const c = $("frame");
  return c.width / c.getBoundingClientRect().width; // image px per CSS px
}

function cross(ctx, u, v, r, colour, width) {
  ctx.strokeStyle = colour; ctx.lineWidth = width;
  ctx.beginPath();
  ctx.moveTo(u - r, v); ctx.lineTo(u + r, v);
  ctx.moveTo(u, v - r); ctx.lineTo(u, v + r);
  ctx.stroke();
}
function xmark(ctx, u, v, r, colour, width) {
  ctx.strokeStyle = colour; ctx.lineWidth = width;
  ctx.beginPath();
  ctx.moveTo(u - r, v - r); ctx.lineTo(u + r, v + r);
  ctx.moveTo(u - r, v + r); ctx.lineTo(u + r, v - r);
  ctx.stroke();
}
function ring(ctx, u, v, r, colour, width, dash) {
  ctx.strokeStyle = colour; ctx.lineWidth = width; ctx.setLineDash(dash || []);
  ctx.beginPath(); ctx.arc(u, v, r, 0, 2 * Math.PI); ctx.stroke();
  ctx.setLineDash([]);
}
function label(ctx, text, u, v, k, colour) {
  ctx.font = `${Math.round(13 * k)}px system-ui, sans-serif`;
  ctx.lineWidth = 3 * k; ctx.strokeStyle = "rgba(0,0,0,0.85)"; ctx.fillStyle = colour;
  ctx.strokeText(text, u, v); ctx.fillText(text, u, v);
}
function polyline(ctx, pts, colour, width) {
  ctx.strokeStyle = colour; ctx.lineWidth = width;
  ctx.beginPath();
  pts.forEach(([u, v], i) => (i ? ctx.lineTo(u + 0.5, v + 0.5) : ctx.moveTo(u + 0.5, v + 0.5)));
  ctx.stroke();
}

function render() {
  const c = $("frame");
  const ctx = c.getContext("2d");
  if (S.image && (c.width !== S.image.width || c.height !== S.image.height)) {
    c.width = S.image.width; c.height = S.image.height;
  }
  if (!S.image) return renderSide();
  ctx.drawImage(S.image, 0, 0);
  const k = imageScale();
  // Canvas coordinates are image px + 0.5 (OpenCV puts pixel centres on integers).
  const P = (uv) => [uv[0] + 0.5, uv[1] + 0.5];
  if (!S.live && $("show-suggest").checked) {
    for (const s of S.suggestions) {
      const [u, v] = P(s.center);
      ring(ctx, u, v, s.radius + 3 * k, "rgba(90,220,255,0.85)", 1.5 * k, [4 * k, 3 * k]);
    }
  }
  const chk = S.check;
  if (chk && chk.overlay && $("show-overlay").checked) {
    for (const pl of chk.overlay.tank) polyline(ctx, pl, "rgba(90,220,255,0.7)", 1.2 * k);
    for (const pl of chk.overlay.cube) polyline(ctx, pl, "rgba(255,90,220,0.75)", 1.2 * k);
    for (const row of chk.markers) {
      if (!row.predicted) continue;
      const [u, v] = P(row.predicted);
      ring(ctx, u, v, 7 * k, "rgba(255,90,220,0.95)", 1.5 * k);
    }
  }
  for (const m of S.markers) {
    if (!m.click && m.saved) {
      const [u, v] = P(m.saved);
      ring(ctx, u, v, 5 * k, "rgba(200,200,200,0.7)", 1 * k);
    }
    if (!m.click) continue;
    const [cu, cv] = P(m.click);
    const flagged = chk && (chk.swapped || []).concat(chk.outlier ? [chk.outlier] : []).includes(m.name);
    // The click: a small dot; the refined centre: a cross beside it, joined by a thin line.
    ctx.fillStyle = "#ffd23f";
    ctx.beginPath(); ctx.arc(cu, cv, 2.5 * k, 0, 2 * Math.PI); ctx.fill();
    if (m.center) {
      const [u, v] = P(m.center);
      ctx.strokeStyle = "rgba(255,210,63,0.8)"; ctx.lineWidth = 1 * k;
      ctx.beginPath(); ctx.moveTo(cu, cv); ctx.lineTo(u, v); ctx.stroke();
      const colour = flagged ? "#ff5b5b" : m.refined ? "#4dff88" : "#ffb347";
      cross(ctx, u, v, 9 * k, "rgba(0,0,0,0.8)", 3.5 * k);
      cross(ctx, u, v, 9 * k, colour, 1.6 * k);
      label(ctx, m.name, u + 11 * k, v - 9 * k, k, colour);
    } else {
      const colour = m.reason ? "#ff5b5b" : "#ffd23f";
      xmark(ctx, cu, cv, 6 * k, colour, 2 * k);
      label(ctx, m.reason ? `${m.name}: no disc` : m.name, cu + 9 * k, cv - 8 * k, k, colour);
    }
  }
  drawLoupe();
  renderSide();
}

function drawLoupe() {
  const l = $("loupe");
  if (!S.pointer || !S.image) { l.hidden = true; return; }
  const c = $("frame");
  const rect = c.getBoundingClientRect();
  const wrap = $("canvas-wrap").getBoundingClientRect();
  const [u, v] = S.pointer;
  const z = S.loupeZoom;
  const span = l.width / z; // image px across the loupe
  const ctx = l.getContext("2d");
  ctx.imageSmoothingEnabled = false;
  ctx.fillStyle = "#000"; ctx.fillRect(0, 0, l.width, l.height);
  ctx.drawImage(c, u + 0.5 - span / 2, v + 0.5 - span / 2, span, span, 0, 0, l.width, l.height);
  cross(ctx, l.width / 2, l.height / 2, 12, "rgba(255,255,255,0.9)", 1);
  ctx.font = "12px system-ui, sans-serif"; ctx.textAlign = "center";
  ctx.lineWidth = 3; ctx.strokeStyle = "rgba(0,0,0,0.8)"; ctx.fillStyle = "#fff";
  const txt = `${u.toFixed(1)}, ${v.toFixed(1)} px · ×${z}`;
  ctx.strokeText(txt, l.width / 2, l.height - 22); ctx.fillText(txt, l.width / 2, l.height - 22);
  ctx.textAlign = "start";
  // Beside the pointer, on the side with room, so it never hides what is being clicked.
  const x = (u + 0.5) / imageScale() + rect.left - wrap.left;
  const y = (v + 0.5) / imageScale() + rect.top - wrap.top;
  const w = l.offsetWidth || 200;
  // Up and to one side, so the disc being aimed at and its neighbours stay in sight.
  l.style.left = `${x + 40 + w < wrap.width ? x + 40 : x - 40 - w}px`;
  l.style.top = `${Math.max(0, Math.min(y - w - 40, wrap.height - w))}px`;
  l.hidden = false;
}

// ------------------------------------------------------------------ the side panel
const CUBE_XY = { P1: [-1, -1], P2: [1, -1], P3: [1, 1], P4: [-1, 1] };
function cubePoint(name) {
  const base = name.replace("'", "");
  const [x, y] = CUBE_XY[base];
  const z = name.endsWith("'") ? 1 : 0;
  return [130 + 62 * x + 30 * y, 62 - 26 * y + 96 * z];
}

function buildCube() {
  const svg = document.createElementNS(SVG, "svg");
  svg.setAttribute("viewBox", "0 0 260 230");
  svg.id = "cube-svg";
  const el = (tag, attrs, parent) => {
    const e = document.createElementNS(SVG, tag);
    for (const [a, v] of Object.entries(attrs)) e.setAttribute(a, v);
    (parent || svg).append(e);
    return e;
  };
  const top = ["P1", "P2", "P3", "P4"].map(cubePoint);
  el("polygon", { points: top.map((p) => p.join(",")).join(" "), class: "water" });
  el("text", { x: 8, y: 16, class: "cube-note" }).textContent = "surface (z = 0)";
  el("text", { x: 8, y: 222, class: "cube-note" }).textContent = "depth D below";
  const edges = [];
  for (const s of ["", "'"]) for (let i = 1; i <= 4; i++) edges.push([`P${i}${s}`, `P${i % 4 + 1}${s}`]);
  for (let i = 1; i <= 4; i++) edges.push([`P${i}`, `P${i}'`]);
  for (const [a, b] of edges) {
    const [p, q] = [cubePoint(a), cubePoint(b)];
    el("line", { x1: p[0], y1: p[1], x2: q[0], y2: q[1], class: "edge" });
  }
  // Lower markers first so the surface ones sit on top where they overlap.
  const names = S.markers.map((m) => m.name).sort((a, b) => b.endsWith("'") - a.endsWith("'"));
  for (const name of names) {
    const [x, y] = cubePoint(name);
    const g = el("g", { class: "dot", "data-name": name, tabindex: 0, role: "button" });
    el("circle", { cx: x, cy: y, r: 15, class: "halo" }, g);
    el("circle", { cx: x, cy: y, r: 10, class: "disc" }, g);
    const t = el("text", { x: x + (name.endsWith("'") ? 0 : 0), y: y + 4, class: "dot-label" }, g);
    t.textContent = name;
    g.addEventListener("click", () => { S.active = name; render(); });
  }
  $("cube").replaceChildren(svg);
}

function rowState(m) {
  if (!m.click) return "todo";
  if (!m.center) return m.reason ? "failed" : "pending";
  return m.refined ? "refined" : "snapped";
}

function renderSide() {
  const chk = S.check;
  const flagged = new Set(chk ? (chk.swapped || []).concat(chk.outlier ? [chk.outlier] : []) : []);
  for (const g of document.querySelectorAll("#cube-svg .dot")) {
    const m = marker(g.dataset.name);
    g.setAttribute("class", `dot ${rowState(m)}${m.name === S.active ? " active" : ""}${flagged.has(m.name) ? " flagged" : ""}`);
  }
  $("next").replaceChildren();
  const nx = $("next");
  if (S.active) {
    nx.append("Click ", Object.assign(document.createElement("b"), { textContent: S.active }),
      S.active.endsWith("'") ? " (below the surface)" : " (at the surface)");
  } else {
    nx.append("All markers clicked: press ", Object.assign(document.createElement("b"), { textContent: "Check" }));
  }
  const rows = new Map(chk ? chk.markers.map((r) => [r.name, r]) : []);
  const tb = document.querySelector("#markers tbody");
  if (tb.children.length !== S.markers.length) buildRows();
  for (const m of S.markers) {
    const tr = tb.querySelector(`tr[data-name="${CSS.escape(m.name)}"]`);
    const st = rowState(m);
    tr.dataset.state = st;
    tr.classList.toggle("active", m.name === S.active);
    tr.classList.toggle("flagged", flagged.has(m.name));
    const c = tr.querySelector(".centre");
    c.textContent = m.center ? `${m.center[0].toFixed(2)}, ${m.center[1].toFixed(2)}${m.refined ? "" : " ≈"}`
      : st === "failed" ? "no disc" : st === "pending" ? "…" : "–";
    c.title = m.reason || (m.refined ? "sub-pixel centre, bias corrected" : m.center ? "snapped to the disc; sub-pixel from four markers on" : "");
    if (m.center) tr.dataset.center = `${m.center[0]},${m.center[1]}`; else delete tr.dataset.center;
    const r = rows.get(m.name);
    tr.querySelector(".resid").textContent = r && r.error_px !== null ? `${r.error_px.toFixed(2)} px · ${r.error_mm.toFixed(1)} mm` : "";
    for (const [i, inp] of tr.querySelectorAll("input").entries()) {
      if (document.activeElement !== inp) inp.value = m.world[i];
    }
  }
  $("undo").disabled = S.undo.length === 0;
  $("check").disabled = S.snapshot === null || S.markers.filter((m) => m.click).length < 4;
  $("save").disabled = S.snapshot === null || S.markers.some((m) => !m.click);
}

function buildRows() {
  const tb = document.querySelector("#markers tbody");
  tb.replaceChildren();
  for (const m of S.markers) {
    const tr = document.createElement("tr");
    tr.dataset.name = m.name;
    const name = document.createElement("td");
    const pick = Object.assign(document.createElement("button"), { textContent: m.name, className: "pick", title: "click this marker next" });
    pick.addEventListener("click", () => { S.active = m.name; render(); });
    name.append(pick);
    const world = document.createElement("td");
    world.className = "world";
    m.world.forEach((v, i) => {
      const inp = Object.assign(document.createElement("input"), { type: "number", step: "0.001", value: v });
      inp.setAttribute("aria-label", `${m.name} ${"xyz"[i]} (m)`);
      inp.addEventListener("change", () => {
        const x = parseFloat(inp.value);
        if (!Number.isFinite(x)) { inp.value = m.world[i]; return; }
        pushUndo(); marker(m.name).world[i] = x; changed();
      });
      world.append(inp);
    });
    const centre = Object.assign(document.createElement("td"), { className: "centre" });
    const resid = Object.assign(document.createElement("td"), { className: "resid" });
    const act = document.createElement("td");
    const clr = Object.assign(document.createElement("button"), { textContent: "✕", className: "clear", title: `clear ${m.name}` });
    clr.addEventListener("click", () => clearMarker(m.name));
    act.append(clr);
    tr.append(name, world, centre, resid, act);
    tb.append(tr);
  }
}

function status() {
  const st = S.state;
  if (!st) return;
  const pill = $("status");
  const fix = st.fix || "–";
  pill.textContent = st.calibrated ? `calibrated · v${st.calibration_version} · ${fix}`
    : fix === "not calibrated" ? fix : `not calibrated · ${fix}`;
  pill.className = `pill ${st.calibrated ? "good" : "warn"}`;
}

// ------------------------------------------------------------------ check and save
function showCheck(chk) {
  S.check = chk;
  document.body.dataset.check = chk.ok ? "ok" : "bad";
  for (const row of chk.markers) {
    const m = marker(row.name);
    if (row.center && chk.refined) { m.center = row.center; m.refined = true; m.reason = null; }
  }
  const lines = chk.messages.slice();
  if (chk.fit) lines.push(`Camera at (${chk.fit.camera_center_m.map((v) => v.toFixed(3)).join(", ")}) m; ${chk.refined ? `centres refined over ${chk.frames_used} frames` : "centres not yet refined"}.`);
  const box = $("messages");
  box.replaceChildren();
  for (const line of lines) {
    const p = document.createElement("p");
    // Mid-calibration a check is a guide: a sound fit of the markers so far is good news.
    p.className = chk.ok || line.startsWith("fit OK") || line.startsWith("Camera at") ? "good"
      : line.startsWith("not clicked yet") ? "info" : "bad";
    p.textContent = line;
    box.append(p);
  }
  render();
}

async function check() {
  $("status").textContent = "checking…";
  document.body.classList.add("busy");
  const r = await api("/api/check", body());
  document.body.classList.remove("busy");
  status();
  if (!r.ok) { say(r.data.error, "bad"); return; }
  showCheck(r.data);
}

async function save(force) {
  const headers = S.state && S.state.token_required && S.token ? { "X-EVLS-Token": S.token } : {};
  $("status").textContent = "checking and saving…";
  document.body.classList.add("busy");
  const r = await api("/api/save", body({ force: !!force }), headers);
  document.body.classList.remove("busy");
  status();
  if (r.ok) {
    $("token-box").hidden = true;
    showCheck(r.data.check);
    say([`Saved ${r.data.saved}` + (r.data.backup ? ` (the old one kept as ${r.data.backup}).` : "."),
      "The daemon uses the new calibration from its next frame."], "good");
    document.body.dataset.saved = "1";
    const v = S.state.calibration_version;
    for (let i = 0; i < 40; i++) {
      await new Promise((res) => setTimeout(res, 250));
      await refreshState();
      if (S.state.calibration_version !== v) break;
    }
    return;
  }
  if (r.data.token_required) {
    S.token = ""; sessionStorage.removeItem("evls-token");
    $("token-box").hidden = false;
    $("token").focus();
    say(r.data.error, "bad");
    document.body.dataset.saveRefused = r.status;
    document.body.dataset.refusals = (parseInt(document.body.dataset.refusals || "0", 10) + 1).toString();
    return;
  }
  if (r.data.check) showCheck(r.data.check);
  say(r.data.error, "bad");
  if (r.data.can_force) {
    const b = Object.assign(document.createElement("button"), { textContent: "Save anyway", id: "force", className: "save" });
    b.addEventListener("click", () => save(true));
    $("messages").append(b);
  }
}

async function refreshState() {
  const r = await api("/api/state");
  if (!r.ok) return;
  S.state = r.data;
  status();
  const link = $("viewer-link");
  if (r.data.viewer_url) {
    // The viewer listens beside the page: reach it on the host this page was reached on.
    const u = new URL(r.data.viewer_url);
    if (!["127.0.0.1", "localhost", "[::1]"].includes(location.hostname)) u.hostname = location.hostname;
    link.href = u.href; link.hidden = false;
  } else link.hidden = true;
}

// ------------------------------------------------------------------ events
function imagePoint(ev) {
  const c = $("frame");
  const rect = c.getBoundingClientRect();
  return [(ev.clientX - rect.left) * (c.width / rect.width) - 0.5,
    (ev.clientY - rect.top) * (c.height / rect.height) - 0.5];
}

async function onCanvasClick(ev) {
  if (!S.image) return;
  let uv = imagePoint(ev);
  if (!S.active) { say("Every marker is clicked: pick one in the diagram or the table to re-click it.", "info"); return; }
  if ((S.live || S.freezing) && !(await freeze())) return;
  // One click on a highlighted disc accepts it.
  const k = imageScale();
  let best = null;
  for (const s of S.suggestions) {
    const d = Math.hypot(uv[0] - s.center[0], uv[1] - s.center[1]);
    if (d <= s.radius + 4 * k && (!best || d < best.d)) best = { d, s };
  }
  if (best) uv = best.s.center.slice();
  setClick(S.active, [Math.round(uv[0] * 100) / 100, Math.round(uv[1] * 100) / 100]);
}

function init() {
  const c = $("frame");
  c.addEventListener("click", onCanvasClick);
  c.addEventListener("mousemove", (ev) => { S.pointer = imagePoint(ev); drawLoupe(); });
  c.addEventListener("mouseleave", () => { S.pointer = null; drawLoupe(); });
  c.addEventListener("wheel", (ev) => {
    if (!S.pointer) return;
    ev.preventDefault();
    S.loupeZoom = Math.max(2, Math.min(16, S.loupeZoom + (ev.deltaY < 0 ? 1 : -1)));
    drawLoupe();
  }, { passive: false });
  $("freeze").addEventListener("click", () => (S.live ? freeze() : goLive()));
  $("undo").addEventListener("click", () => {
    if (!S.undo.length) return;
    S.markers = JSON.parse(S.undo.pop());
    S.active = nextTodo() || S.active;
    changed(); refine();
  });
  $("clear-all").addEventListener("click", () => {
    pushUndo();
    for (const m of S.markers) { m.click = null; m.center = null; m.refined = false; m.reason = null; }
    S.active = nextTodo(); changed();
  });
  $("defaults").addEventListener("click", () => {
    const s = parseFloat($("side-m").value), d = parseFloat($("depth-m").value);
    if (!(s > 0 && d > 0)) { say("The side and D must be positive numbers of metres.", "bad"); return; }
    pushUndo();
    const xy = { P1: [-s / 2, -s / 2], P2: [s / 2, -s / 2], P3: [s / 2, s / 2], P4: [-s / 2, s / 2] };
    for (const m of S.markers) {
      const b = m.name.replace("'", "");
      if (xy[b]) m.world = [xy[b][0], xy[b][1], m.name.endsWith("'") ? -d : 0];
    }
    changed();
  });
  $("check").addEventListener("click", check);
  $("save").addEventListener("click", () => save(false));
  $("token-box").addEventListener("submit", (ev) => {
    ev.preventDefault();
    S.token = $("token").value;
    sessionStorage.setItem("evls-token", S.token);
    save(false);
  });
  for (const id of ["show-suggest", "show-overlay"]) $(id).addEventListener("change", render);
  document.addEventListener("keydown", (ev) => {
    if (ev.target.tagName === "INPUT") return;
    if (ev.key === "z" || ev.key === "Z") $("undo").click();
  });
  window.addEventListener("resize", render);
}

async function start() {
  init();
  await refreshState();
  if (!S.state) { say("Cannot reach the EVLS daemon.", "bad"); return; }
  resetMarkers(S.state);
  $("side-m").value = S.state.defaults.side_m;
  $("depth-m").value = S.state.defaults.depth_m;
  buildCube();
  render();
  await loadLive();
  setInterval(loadLive, LIVE_MS);
  setInterval(refreshState, 2000);
  document.body.dataset.ready = "1";
}

start();
